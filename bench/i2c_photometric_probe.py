"""Does the photometric refinement turn the RGB-only route's near misses into right poses? (issue #5)

    python bench/i2c_photometric_probe.py --views 20
        # -> bench/results/i2c_photometric_probe.json and .png

On development views (``models.data.rgbd`` seeds 99,200.. : the training range, never trained on; the i2c model
saw seeds < 3,000; 640 x 480, 200,000-point coloured clouds as in the benchmark), route "matching" of the
served i2c model is run with the photometric refinement off, which gives the plan's pose. Then
``service.pipeline.photometric.refine_photometric`` is run from that pose under each setting in SETTINGS, with the
``keep_refined`` guard as served. Reported per setting: recall (RMSE < 0.1 m), the median errors of the right
poses, and the refinement's time.

With ``--candidates N`` it also refines the plan's N best distinct poses (by plan support) and keeps the
lowest photometric cost: a probe of a multi-hypothesis photometric choice, which is not served.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import load_average, machine, summary_axes, write_results  # noqa: E402
from bench.image_to_cloud import pose_errors, synthetic_cases  # noqa: E402

DEV_SEEDS = range(99_200, 99_400)
SETTINGS: dict[str, dict[str, Any]] = {
    "served": {},
    "coarse_start_80px": {"photometric_widths": [80, 160, 320]},
    "coarse_start_80px_25_iterations": {"photometric_widths": [80, 160, 320], "photometric_iterations": 25},
    "points_30000": {"photometric_points": 30000},
    "points_10000": {"photometric_points": 10000},
}


def main() -> None:
    import cv2

    from service.pipeline.image_to_cloud import I2CModel, ImageToCloudPipeline
    from service.pipeline.photometric import PHOTOMETRIC_DEFAULTS, keep_refined, refine_photometric
    from service.settings import DEFAULT_I2C_MODEL_DIR

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--candidates", type=int, default=5, help="the multi-hypothesis probe's N (0: skip it)")
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_I2C_MODEL_DIR)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "i2c_photometric_probe.json")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    m = I2CModel.load(args.model_dir, args.threads)
    m.pose_cfg["photometric"] = False                                   # the plan's pose; refined below
    pipe = ImageToCloudPipeline(None, m)
    cases = synthetic_cases(args.views, 640, 480, 200_000, start=0, seeds=DEV_SEEDS)
    rows: list[dict[str, Any]] = []
    for c in cases:
        colors = c["cloud_colors"].astype(np.float64) / 255.0
        img01 = c["image"].astype(np.float32) / 255.0
        kk = c["k"].matrix()
        r = pipe._rgb(c["image"], c["cloud"], c["k"], None, 0, 1, lambda *a: None, colors)
        t_plan = r.transformation
        row: dict[str, Any] = {"name": c["name"], "plan": pose_errors(t_plan, c["gt"], c["cloud"])}
        for name, kw in SETTINGS.items():
            t0 = time.perf_counter()
            pr = refine_photometric(t_plan, img01, kk, c["cloud"], colors, cv2, **{**PHOTOMETRIC_DEFAULTS, **kw})
            t = pr.transformation if keep_refined(pr) else t_plan
            row[name] = {**pose_errors(t, c["gt"], c["cloud"]), "time_s": time.perf_counter() - t0,
                         "kept": keep_refined(pr), "explained": pr.explained}
        if args.candidates > 0 and r.registered:
            row["multi"] = multi_candidate(pipe, c, colors, img01, kk, args.candidates, cv2)
        rows.append(row)
        print(c["name"], f"plan {row['plan']['rmse']:.3f} m -> served {row['served']['rmse']:.3f} m", flush=True)
    methods = ["plan"] + list(SETTINGS) + (["multi"] if args.candidates > 0 else [])
    summary = {}
    for name in methods:
        got = [r[name] for r in rows if name in r]
        ok = [g for g in got if g["rmse"] < 0.1]
        summary[name] = {"views": len(rows), "registered": len(ok), "recall": len(ok) / max(1, len(rows)),
                         "median_rre_deg_ok": float(np.median([g["rre"] for g in ok])) if ok else None,
                         "median_rmse_m_ok": float(np.median([g["rmse"] for g in ok])) if ok else None,
                         "median_time_s": float(np.median([g["time_s"] for g in got])) if got and "time_s" in got[0]
                         else None}
        if name == "multi":
            summary[name]["oracle_registered"] = int(sum(r["multi"]["oracle"] for r in rows if "multi" in r))
    results = {"summary": summary, "per_view": rows, "meta": {
        "views": f"models.data.rgbd seeds {DEV_SEEDS.start}..{DEV_SEEDS.start + args.views - 1} (training range, "
                 "never trained on), 640x480, 200,000-point coloured clouds",
        "model": m.manifest.info(), "settings": SETTINGS, "defaults": PHOTOMETRIC_DEFAULTS,
        "multi": f"the plan's {args.candidates} best distinct poses (0.2 m / 10°) refined, lowest final cost kept",
        "criteria": "recall: RMSE < 0.1 m over the cloud points",
        "machine": machine(), "load_average_at_end": load_average(),
        "command": "python bench/i2c_photometric_probe.py " + " ".join(sys.argv[1:])}}
    for name, v in summary.items():
        print(f"{name:34s} {v['registered']}/{v['views']}")
    write_results(results, args.out, plot)


def multi_candidate(pipe: Any, c: dict[str, Any], colors: np.ndarray, img01: np.ndarray, kk: np.ndarray, n: int,
                    cv2: Any) -> dict[str, Any]:
    """Refine the plan's n best distinct poses; the lowest final cost wins (and whether any was right)."""
    from service.pipeline.photometric import distinct_poses, keep_refined, refine_photometric
    from service.pipeline.plan_pnp import PLAN_PNP_DEFAULTS, plan_pnp

    m = pipe.i2c
    mp = pipe.matching_plans(c["image"], c["cloud"], colors, None, 0, 1, lambda *a: None, {})
    cen = mp.centre
    pp = plan_pnp(mp.plans[0], mp.pixels, mp.cloud_inputs.points_c.astype(np.float64), kk, mp.threshold_px, 0, cv2,
                  **{k: m.pose_cfg[k] for k in PLAN_PNP_DEFAULTS})
    if pp.transformation is None:
        return {"rmse": np.inf, "rre": np.inf, "rte": np.inf, "oracle": False, "time_s": 0.0}
    order = np.argsort(-pp.refined_scores)
    poses = np.concatenate([pp.transformation[None], pp.refined[order]])
    cands = [poses[i] for i in distinct_poses(poses, n)]
    gt_c = c["gt"].copy()
    gt_c[:3, 3] = c["gt"][:3, 3] + c["gt"][:3, :3] @ cen                  # the centred cloud's frame
    t0 = time.perf_counter()
    best: tuple[float, np.ndarray] = (np.inf, cands[0])
    oracle = False
    for t in cands:
        pr = refine_photometric(t, img01, kk, c["cloud"] - cen, colors, cv2)
        tt, cost = (pr.transformation, pr.cost_after) if keep_refined(pr) else (t, pr.cost_before)
        oracle |= pose_errors(tt, gt_c, c["cloud"] - cen)["rmse"] < 0.1
        if cost < best[0]:
            best = (cost, tt)
    return {**pose_errors(best[1], gt_c, c["cloud"] - cen), "oracle": bool(oracle),
            "time_s": time.perf_counter() - t0, "candidates": len(cands)}


def plot(results: dict[str, Any], path: Path) -> None:
    got = summary_axes(results)
    if got is None:
        return
    fig, ax, s, names = got
    ax.bar(range(len(names)), [100.0 * s[n]["recall"] for n in names], color="tab:blue")
    if "multi" in s:
        ax.scatter([names.index("multi")], [100.0 * s["multi"]["oracle_registered"] / max(1, s["multi"]["views"])],
                   marker="_", s=400, color="k", label="multi, oracle choice")
        ax.legend(fontsize=8)
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("recall, RMSE < 0.1 m (%)")
    ax.set_title(f"RGB-only route matching, photometric refinement, {s['plan']['views']} development views",
                 fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
