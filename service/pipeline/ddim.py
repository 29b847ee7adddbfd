"""DDIM update in NumPy: pure functions over an immutable schedule read from the manifest.

Notation (paper Sec. 3.4, eq. (12) of Song et al. DDIM; same names as models/diffusion.py):
    t            a training-timestep value in [0, T-1];  i  a position in ``timesteps``
    alpha_bar    (T,) float64, cumulative product of (1 - beta), shipped in manifest["schedule"]
    x_t          noisy matching matrix E_t (N, M);   x0_pred  g_theta's prediction of E_0
    eps_pred     (x_t - sqrt(a_t) x0_pred) / sqrt(1 - a_t)
    x_prev       sqrt(a_prev) x0_pred + sqrt(1 - a_prev) eps_pred          (eta = 0, deterministic)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray


def inference_timesteps(num_steps: int, num_train_timesteps: int) -> NDArray[np.int64]:
    """The manifest's ``timestep_spacing = linspace_int_descending`` rule: -> (S + 1,) int64, descending to 0.

    Must equal ``models.schedule.inference_timesteps`` (tests/export/test_contract.py checks it)."""
    t = np.linspace(0, num_train_timesteps - 1, num_steps + 1).astype(np.int64)
    return t[::-1].copy()


@dataclass(frozen=True)
class DdimSchedule:
    alpha_bar: NDArray[np.float64]     # (T,)
    timesteps: NDArray[np.int64]       # (S + 1,), descending, last 0

    @classmethod
    def from_manifest(cls, schedule: Mapping[str, Any], num_steps: int | None = None) -> "DdimSchedule":
        """Default S uses the shipped ``timesteps`` array; another S applies the declared spacing rule."""
        ab = np.asarray(schedule["alpha_bar"], dtype=np.float64)
        if num_steps is None or num_steps == len(schedule["timesteps"]) - 1:
            ts = np.asarray(schedule["timesteps"], dtype=np.int64)
        else:
            if schedule.get("timestep_spacing") != "linspace_int_descending":
                raise ValueError(f"unknown timestep_spacing {schedule.get('timestep_spacing')!r}")
            ts = inference_timesteps(num_steps, int(schedule["num_train_timesteps"]))
        return cls(ab, ts)

    @property
    def num_steps(self) -> int:
        return len(self.timesteps) - 1

    def alpha_bar_t(self, i: int) -> float:
        return float(self.alpha_bar[self.timesteps[i]])

    def alpha_bar_prev(self, i: int) -> float:
        return float(self.alpha_bar[self.timesteps[i + 1]])


def ddim_step(s: DdimSchedule, i: int, x_t: NDArray[np.floating], x0_pred: NDArray[np.floating]) -> NDArray[np.floating]:
    """Deterministic DDIM update (eta = 0): x_t at timesteps[i] -> x at timesteps[i + 1]."""
    a_t, a_prev = s.alpha_bar_t(i), s.alpha_bar_prev(i)
    eps_pred = (x_t - np.sqrt(a_t) * x0_pred) / np.sqrt(1.0 - a_t)
    return np.sqrt(a_prev) * x0_pred + np.sqrt(1.0 - a_prev) * eps_pred


def rigid_noise(rng: np.random.Generator, shape: tuple[int, int], scale: float) -> NDArray[np.float32]:
    """The starting x_T: f_eps(e) = sign(e) * frac(|e|) * scale, e ~ N(0, 1), same law as training's noise."""
    e = rng.standard_normal(shape)
    return (np.sign(e) * np.modf(np.abs(e))[0] * scale).astype(np.float32)


def initial_noise(kind: str, rng: np.random.Generator, shape: tuple[int, int], scale: float) -> NDArray[np.float32]:
    """x_T of the variant: "rigid" (f_eps above) or "deformable" (plain N(0, 1), paper eq. (4))."""
    if kind == "deformable":
        return rng.standard_normal(shape).astype(np.float32)
    if kind != "rigid":
        raise ValueError(f"unknown noise {kind!r}")
    return rigid_noise(rng, shape, scale)
