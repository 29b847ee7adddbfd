"""How good are the RGB-only route "matching"'s 2-D/3-D matches, and is PnP what loses the pose? (issue #5)

    python bench/i2c_matching_probe.py --checkpoint runs/i2c-ctrl/diffreg-i2c-0.1.9.pt \
        --checkpoint models/checkpoints/diffreg-i2c-0.2.0.pt --samples 60
    python bench/i2c_matching_probe.py --checkpoint models/checkpoints/diffreg-i2c-0.2.0.pt \
        --checkpoint models/checkpoints/diffreg-i2c-0.2.1.pt --samples 60 --out bench/results/i2c_matching_probe-0.2.1.json
    python bench/i2c_matching_probe.py --checkpoint models/checkpoints/diffreg-i2c-0.2.1.pt \
        --checkpoint models/checkpoints/diffreg-i2c-0.2.2.pt --checkpoint models/checkpoints/diffreg-i2c-0.2.3.pt \
        --samples 60 --out bench/results/i2c_matching_probe-0.2.3.json
        # -> bench/results/i2c_matching_probe.json and .png

For each i2c checkpoint (torch, S = 1 DDIM step, x_T seeded as in training's validation), on development
samples (training-range seeds ``VAL_SEEDS.stop ..``, never trained on; 160 x 120 renders as in training, clouds
in a random frame): the inlier ratio of the correspondences (GT patch point within ``matching.gt_radius`` of
its superpoint) and the registration recall (RMSE < 0.1 m over the cloud points) for several ways of turning
the plan into a pose:

    mutual_0.05      mutual maxima with plan mass >= 0.05 (the training config's pose.min_confidence), OpenCV
                     EPnP + RANSAC (2,000 iterations, 8 px at 160 wide), Levenberg-Marquardt on the inliers
    mutual_all       the same without the mass threshold: what the route did with pose.method "ransac" (its
                     exports set pose.min_confidence = 0)
    rows_ap3p        every patch's best superpoint (one per patch), AP3P + RANSAC, 10,000 iterations, then LM
    top2_ap3p        every patch's two best superpoints, the same
    plan             pose.method "plan", what the route does now (service.pipeline.plan_pnp: AP3P hypotheses
                     from the two best per patch, verified by the whole plan), with the manifest defaults
    plan_oracle      not a method: any of the refined hypotheses that "plan" scored is right (what a perfect
                     verification could reach from those hypotheses)

When every row is low, the matches are the limit, not the solver.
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

from bench.common import load_average, machine, pyplot, write_results  # noqa: E402
from service.pipeline.plan_pnp import PLAN_PNP_DEFAULTS, plan_pnp  # noqa: E402

VARIANTS = ("mutual_0.05", "mutual_all", "rows_ap3p", "top2_ap3p", "plan")


def _rows(plan: np.ndarray, per_row: int) -> np.ndarray:
    """The ``per_row`` best superpoints of every patch -> (K, 3) [patch, superpoint, mass]."""
    j = np.argsort(-plan, axis=1)[:, :per_row]
    i = np.repeat(np.arange(len(plan)), per_row)
    return np.stack([i, j.ravel(), plan[i, j.ravel()]], axis=1).astype(np.float64)


def variants(thr: float) -> dict[str, Callable[[np.ndarray, Any, int], tuple[np.ndarray, np.ndarray | None]]]:
    """name -> f(plan, sample, seed) -> (correspondences (K, 3), pose or None)."""
    from service.pipeline.image_to_cloud import _cv2, mutual_max, solve_pnp
    from service.pipeline.images import Intrinsics

    def intrinsics(s: Any) -> Intrinsics:
        return Intrinsics(float(s.K[0, 0]), float(s.K[1, 1]), float(s.K[0, 2]), float(s.K[1, 2]))

    def mutual(plan: np.ndarray, s: Any, seed: int, min_conf: float = 0.05) -> tuple[np.ndarray, np.ndarray | None]:
        corr = mutual_max(plan, min_conf)
        i, j = corr[:, 0].astype(int), corr[:, 1].astype(int)
        T, _ = solve_pnp(s.img_pixels[i].astype(np.float64), s.cloud.points_c[j].astype(np.float64), intrinsics(s),
                         thr, 2000, seed)
        return corr, T

    def rows(per_row: int) -> Callable[[np.ndarray, Any, int], tuple[np.ndarray, np.ndarray | None]]:
        def run(plan: np.ndarray, s: Any, seed: int) -> tuple[np.ndarray, np.ndarray | None]:
            corr = _rows(plan, per_row)
            i, j = corr[:, 0].astype(int), corr[:, 1].astype(int)
            T, _ = solve_pnp(s.img_pixels[i].astype(np.float64), s.cloud.points_c[j].astype(np.float64),
                             intrinsics(s), thr, 10000, seed, solver="ap3p")
            return corr, T
        return run

    def plan_verified(plan: np.ndarray, s: Any, seed: int) -> tuple[np.ndarray, np.ndarray | None]:
        r = plan_pnp(plan, s.img_pixels.astype(np.float64), s.cloud.points_c.astype(np.float64),
                     intrinsics(s).matrix(), thr, seed, _cv2(), **PLAN_PNP_DEFAULTS)
        plan_verified.refined = r.refined                                 # type: ignore[attr-defined]
        return r.correspondences, r.transformation

    return {"mutual_0.05": mutual, "mutual_all": lambda p, s, seed: mutual(p, s, seed, 0.0),
            "rows_ap3p": rows(1), "top2_ap3p": rows(2), "plan": plan_verified}


def probe(checkpoint: Path, samples: int, cache: Path) -> dict[str, Any]:
    import torch

    from models.data.i2c_dataset import I2CSampler, build_cache
    from models.train_i2c import VAL_SEEDS, final_plan, inlier_ratio, load_model, registration_metrics
    torch.set_num_threads(1)
    model, cfg = load_model(checkpoint)
    im = cfg.image
    files = build_cache(range(VAL_SEEDS.stop, VAL_SEEDS.stop + samples), im.width, im.height, im.stride,
                        cfg.matching.gt_radius, cfg.preprocess, cache, desc="development samples")
    sampler = I2CSampler(files)
    rng = np.random.default_rng(0)                                         # fixed cloud frames, unjittered images
    cases = [sampler.get(i, rng, jitter=False) for i in range(len(sampler))]
    fns = variants(float(cfg.pose.reprojection_px))
    rr: dict[str, list[bool]] = {v: [] for v in fns}
    ir: dict[str, list[float]] = {v: [] for v in fns}
    n_corr: dict[str, list[int]] = {v: [] for v in fns}
    oracle: list[bool] = []                    # any refined hypothesis of "plan" right
    t0 = time.perf_counter()
    for si, s in enumerate(cases):
        plan = final_plan(model, s, cfg, 1)
        for name, fn in fns.items():
            corr, T = fn(plan, s, si)
            rr[name].append(registration_metrics(T, s)["rmse"] < 0.1)
            ir[name].append(inlier_ratio(corr, s, cfg.matching.gt_radius))
            n_corr[name].append(len(corr))
        refined = getattr(fns["plan"], "refined", None)
        oracle.append(refined is not None and any(registration_metrics(T, s)["rmse"] < 0.1 for T in refined))
    print(f"{checkpoint}: {len(cases)} samples in {time.perf_counter() - t0:.0f} s")
    return {"checkpoint": str(checkpoint.relative_to(ROOT) if checkpoint.is_relative_to(ROOT) else checkpoint),
            "model": cfg.model_name, "version": cfg.version, "cloud_color": bool(cfg.fusion.cloud_color),
            "samples": len(cases),
            "variants": {v: {"recall": float(np.mean(rr[v])), "registered": int(np.sum(rr[v])),
                             "mean_inlier_ratio": float(np.mean(ir[v])),
                             "median_correspondences": float(np.median(n_corr[v]))} for v in fns},
            "plan_oracle": {"recall": float(np.mean(oracle)), "registered": int(np.sum(oracle)),
                            "note": "any of the refined hypotheses plan_pnp scored is right: not a method"}}


def plot(results: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    runs = results["models"]
    x = np.arange(len(VARIANTS))
    w = 0.8 / max(1, len(runs))
    for k, r in enumerate(runs):
        label = f"{r['model']} {r['version']}" + (" (colour)" if r["cloud_color"] else "")
        for ax, key, scale in ((axes[0], "mean_inlier_ratio", 100.0), (axes[1], "recall", 100.0)):
            ax.bar(x + k * w, [r["variants"][v][key] * scale for v in VARIANTS], w, label=label)
        if "plan_oracle" in r:                 # what a perfect choice among plan's refined hypotheses would reach
            axes[1].scatter([x[-1] + k * w], [100.0 * r["plan_oracle"]["recall"]], marker="_", s=300, color="k",
                            label="plan, oracle choice" if k == 0 else None)
    for ax, title in ((axes[0], "inlier ratio of the matches (%)"), (axes[1], "recall, RMSE < 0.1 m (%)")):
        ax.set_xticks(x + w * (len(runs) - 1) / 2, VARIANTS, fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[1].legend(fontsize=8)
    fig.suptitle(f"RGB-only matching, {runs[0]['samples'] if runs else 0} development samples, S = 1", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, action="append", required=True, help="i2c checkpoint (repeatable)")
    ap.add_argument("--samples", type=int, default=60)
    ap.add_argument("--cache", type=Path, default=ROOT / "cache" / "i2c-dev")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "i2c_matching_probe.json")
    args = ap.parse_args()
    runs = [probe(c.resolve(), args.samples, args.cache) for c in args.checkpoint]
    results = {"models": runs, "meta": {
        "samples": f"models.train_i2c.VAL_SEEDS.stop + [0, {args.samples}) (training range, never trained on), "
                   "160x120, fixed random cloud frames",
        "criteria": "recall: RMSE < 0.1 m over the cloud points; inlier: GT patch point within matching.gt_radius "
                    "of its superpoint; S = 1",
        "variants": {"mutual_0.05": "mutual max, mass >= 0.05, EPnP RANSAC 2000, 8 px",
                     "mutual_all": "mutual max, any mass (pose.method ransac)",
                     "rows_ap3p": "best superpoint per patch, AP3P RANSAC 10000", "top2_ap3p": "two best per patch",
                     "plan": "pose.method plan (served): plan_pnp, " + ", ".join(
                         f"{k} {v}" for k, v in PLAN_PNP_DEFAULTS.items())},
        "machine": machine(), "load_average_at_end": load_average(),
        "command": "python bench/i2c_matching_probe.py " + " ".join(sys.argv[1:])}}
    for r in runs:
        print(r["model"], r["version"], {v: (round(d["recall"], 3), round(d["mean_inlier_ratio"], 3))
                                         for v, d in r["variants"].items()})
    write_results(results, args.out, plot)


if __name__ == "__main__":
    main()
