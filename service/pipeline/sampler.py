"""The DDIM loop: the only loop that touches onnxruntime."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from service.pipeline.ddim import DdimSchedule, ddim_step, initial_noise
from service.pipeline.graphs import OrtGraph


@dataclass(frozen=True)
class SampleResult:
    x0_pred: NDArray[np.float32]            # (N, M) last prediction of E_0 (a Sinkhorn plan)
    warps: list[NDArray[np.float32]]        # per step, the pose g_theta read off x_t (4, 4); [] without one


def sample(denoiser: OrtGraph, schedule: DdimSchedule, feats: dict[str, NDArray[np.float32]],
           shape: tuple[int, int], rng: np.random.Generator, noise_scale: float,
           on_step: Callable[[int, int], None] | None = None, noise: str = "rigid") -> SampleResult:
    """x_T ~ the variant's noise (manifest config.matching.noise), then S steps of x0_pred = g_theta(x_t, t),
    x_t <- DDIM(x_t, x0_pred)."""
    x_t = initial_noise(noise, rng, shape, noise_scale)
    x0_pred = x_t
    warps = []
    t_dtype = denoiser.dtype("t")
    for i, t in enumerate(schedule.timesteps[:-1]):
        out = denoiser.run(x_t=x_t, t=np.array([t], dtype=t_dtype), **feats)
        x0_pred = out["x0_pred"]
        if "warp_src_to_ref" in out:                 # 3-D variants; the image-to-cloud denoiser has no warp
            warps.append(out["warp_src_to_ref"])
        x_t = ddim_step(schedule, i, x_t, x0_pred).astype(np.float32)
        if on_step is not None:
            on_step(i + 1, schedule.num_steps)
    return SampleResult(x0_pred, warps)
