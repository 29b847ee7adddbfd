"""Experiment (not a service option): does a robust pose between DDIM steps let S > 1 help?

    python bench/consensus_steps.py --steps 20      # -> bench/results/consensus_steps.json

bench/steps_diagnosis.py shows that the pose g_theta reads off the sampler's x_t (weighted Procrustes, inside
the denoiser graph) is wrong for most pairs, while on training inputs it is right at small t. This run
replaces, between steps, the prediction x0_pred that the DDIM update uses by its *consensus projection*:
RANSAC on x0_pred's correspondences, then each entry (i, j) weighted by exp(-(|T s_i - r_j| / sigma)^2), so
the next x_t's mutual maxima, and with them the warp, follow the robust pose. The denoiser graph and the
final x0_pred are untouched. Same training-range pairs and criterion as bench/compare_models.py, whose
results file holds the plain S = 1 / S = 20 recall of the same model on the same pairs.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import service.pipeline as pipeline_module  # noqa: E402
from bench.common import machine, write_results  # noqa: E402
from bench.compare_models import SPLITS, recall, train_range_pairs  # noqa: E402
from service.pipeline.ddim import DdimSchedule, ddim_step, initial_noise  # noqa: E402
from service.pipeline.graphs import OrtGraph  # noqa: E402
from service.pipeline.pose import apply_transform, extract_correspondences, ransac_rigid  # noqa: E402
from service.pipeline.sampler import SampleResult  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402


def consensus_sampler(sigma: float, threshold: float, iterations: int) -> Callable[..., SampleResult]:
    """A drop-in for service.pipeline.sampler.sample with the consensus projection between steps."""
    def sample(denoiser: OrtGraph, schedule: DdimSchedule, feats: dict[str, np.ndarray], shape: tuple[int, int],
               rng: np.random.Generator, noise_scale: float, on_step: Callable[[int, int], None] | None = None,
               noise: str = "rigid") -> SampleResult:
        x_t = initial_noise(noise, rng, shape, noise_scale)
        x0_pred, warps = x_t, []
        src, ref = feats["src_points_c"].astype(np.float64), feats["ref_points_c"].astype(np.float64)
        steps = schedule.timesteps[:-1]
        for i, t in enumerate(steps):
            out = denoiser.run(x_t=x_t, t=np.array([t], dtype=denoiser.dtype("t")), **feats)
            x0_pred = out["x0_pred"]
            warps.append(out["warp_src_to_ref"])
            if i < len(steps) - 1:
                corr = extract_correspondences(x0_pred, 0.0)
                idx_s, idx_r = corr[:, 0].astype(np.int64), corr[:, 1].astype(np.int64)
                pose = ransac_rigid(src[idx_s], ref[idx_r], corr[:, 2], threshold, iterations,
                                    np.random.default_rng([i, 7])).transform_src_to_ref
                d = np.linalg.norm(apply_transform(pose, src)[:, None, :] - ref[None, :, :], axis=2)
                x0_used = (x0_pred * np.exp(-(d / sigma) ** 2)).astype(np.float32)
            else:
                x0_used = x0_pred
            x_t = ddim_step(schedule, i, x_t, x0_used).astype(np.float32)
            if on_step is not None:
                on_step(i + 1, schedule.num_steps)
        return SampleResult(x0_pred, warps)
    return sample


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR)
    ap.add_argument("--steps", type=int, nargs="+", default=[20])
    ap.add_argument("--sigma", type=float, default=0.1, help="m: width of the consensus weight")
    ap.add_argument("--ransac-iterations", type=int, default=3000, help="per step")
    ap.add_argument("--pairs-per-split", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "consensus_steps.json")
    args = ap.parse_args()
    pipe = pipeline_module.RegistrationPipeline.load(args.model_dir, threads=args.threads)
    thr = float(pipe.config["pose"]["inlier_threshold"])
    pipeline_module.sample = consensus_sampler(args.sigma, thr, args.ransac_iterations)   # this process only
    rng = np.random.default_rng(11)                                       # the pairs of bench/compare_models.py
    splits = {k: train_range_pairs(args.pairs_per_split, lo, hi, first, rng) for k, (lo, hi, first) in SPLITS.items()}
    recalls: dict[str, Any] = {}
    for s in args.steps:
        for name, pairs in splits.items():
            t0 = time.time()
            rec = recall(pipe, pairs, s)
            recalls[f"S{s}_{name}"] = rec
            print(f"consensus S={s} {name}: recall {rec:.3f} ({time.time() - t0:.0f} s)", flush=True)
    res = {"recall": recalls, "meta": {"model": pipe.manifest.data["model_name"], "version": pipe.manifest.version,
                                      "sigma_m": args.sigma, "ransac_iterations_per_step": args.ransac_iterations,
                                      "pairs_per_split": args.pairs_per_split, "machine": machine(),
                                      "command": "python bench/consensus_steps.py " + " ".join(sys.argv[1:])}}
    write_results(res, args.out)


if __name__ == "__main__":
    main()
