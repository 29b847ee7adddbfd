"""Which pose settings of the RGB-only route "matching" register most development views? (issue #5)

    python bench/i2c_choice_probe.py --views 60
        # -> bench/results/i2c_choice_probe.json and .png

On development views (``models.data.rgbd`` seeds 99,200.. : the training range, never trained on; the i2c model
saw seeds < 3,000; 640 x 480, 200,000-point coloured clouds as in the benchmark) the served route (``_rgb``, the
whole pipeline after decoding, num_hypotheses 3) is run under each variant of its pose settings in VARIANTS
(overrides of the manifest's ``pose``). Reported per variant: recall (RMSE < 0.1 m), how many answers were
``ok`` and how many of those were right, and the median time of the route.

"before_choice" is the route as served before the photometric choice (the PnP's own pick refined, 5,000 / 300
hypotheses); "served" is the defaults. Settings chosen here are chosen on development views; the benchmark's
held-out views (bench/image_to_cloud.py) are not looked at.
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
VARIANTS: dict[str, dict[str, Any]] = {
    "before_choice": {"photometric_candidates": 0, "hypotheses": 5000, "keep": 300},
    "served": {},
    # the route before the search around the answer (service.pipeline.photometric.polish) was added
    "no_search": {"photometric_search_rounds": 0},
    "search_1": {"photometric_search_rounds": 1},
    "search_200": {"photometric_search_poses": 200},
    # the PnP's plan verification at half its hypotheses and kept poses (5,000 / 300 before the photometric choice)
    "plan_5000": {"hypotheses": 5000, "keep": 300},
    "plan_5000_search_1": {"hypotheses": 5000, "keep": 300, "photometric_search_rounds": 1},
    # more search, now that it is cheaper: a third round; three candidates refined per round
    "search_3": {"photometric_search_rounds": 3},
    "search_c3": {"photometric_search_candidates": 3},
    "candidates_1": {"photometric_candidates": 1},
    "candidates_8": {"photometric_candidates": 8},
    "hypotheses_20000": {"hypotheses": 20000, "keep": 600},
    # a second patch grid offset by half a patch (4 of the model's 8-pixel stride): another backbone pass and
    # plan, whose hypotheses join the pool the photometric choice picks from
    "shifts_2": {"grid_shifts": [[0, 0], [4, 4]]},
    "shifts_2_h5000": {"grid_shifts": [[0, 0], [4, 4]], "hypotheses": 5000, "keep": 300},
    # the plan's support in the choice (explained + w * support / best support), and the PnP's own pick refined too;
    # served since session 29: the pick and w = 0.6. no_plan: the choice by the colours alone, as before
    "no_plan": {"photometric_plan_weight": 0.0, "photometric_with_pick": False},
    "plan_w0.15": {"photometric_plan_weight": 0.15, "photometric_with_pick": False},
    "plan_w0.3": {"photometric_plan_weight": 0.3, "photometric_with_pick": False},
    "plan_w0.6": {"photometric_plan_weight": 0.6, "photometric_with_pick": False},
    "pick": {"photometric_with_pick": True, "photometric_plan_weight": 0.0},
    "pick_plan_w0.3": {"photometric_with_pick": True, "photometric_plan_weight": 0.3},
    "pick_plan_w0.6": {"photometric_with_pick": True, "photometric_plan_weight": 0.6},
    "plan_w1.0": {"photometric_plan_weight": 1.0, "photometric_with_pick": False},
    # more of the best supported hypotheses among the candidates (with the pick and w = 0.6)
    "plan_cand_2": {"photometric_plan_candidates": 2},
    "plan_cand_4": {"photometric_plan_candidates": 4},
    "pick_plan_w1.0": {"photometric_plan_weight": 1.0},
    "candidates_6": {"photometric_candidates": 6},
}


def main() -> None:
    import cv2

    from service.pipeline.image_to_cloud import I2CModel, ImageToCloudPipeline
    from service.settings import DEFAULT_I2C_MODEL_DIR

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=60)
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names from VARIANTS")
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_I2C_MODEL_DIR)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "i2c_choice_probe.json")
    args = ap.parse_args()
    names = [n for n in args.variants.split(",") if n]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        ap.error(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    cv2.setNumThreads(1)
    m = I2CModel.load(args.model_dir, args.threads)
    served = dict(m.pose_cfg)
    pipe = ImageToCloudPipeline(None, m)
    cases = synthetic_cases(args.views, 640, 480, 200_000, start=0, seeds=DEV_SEEDS)
    rows: list[dict[str, Any]] = []
    for c in cases:
        colors = c["cloud_colors"].astype(np.float64) / 255.0
        row: dict[str, Any] = {"name": c["name"]}
        for name in names:
            m.pose_cfg = {**served, **VARIANTS[name]}
            t0 = time.perf_counter()
            r = pipe._rgb(c["image"], c["cloud"], c["k"], None, 0, 3, lambda *a: None, colors)
            row[name] = {**pose_errors(r.transformation, c["gt"], c["cloud"]), "status": r.status,
                         "time_s": time.perf_counter() - t0, "photometric": {
                             k: v for k, v in (r.photometric_refinement or {}).items()
                             if not (isinstance(v, float) and not np.isfinite(v))}}
        rows.append(row)
        print(c["name"], " ".join(f"{n} {row[n]['rmse']:.3f}" for n in names), flush=True)
    m.pose_cfg = served
    summary = {}
    for name in names:
        got = [r[name] for r in rows]
        right = [g["rmse"] < 0.1 for g in got]
        ok = [g["status"] == "ok" for g in got]
        summary[name] = {"views": len(rows), "registered": int(sum(right)), "recall": sum(right) / max(1, len(rows)),
                         "status_ok": int(sum(ok)), "status_ok_right": int(sum(a and b for a, b in zip(ok, right))),
                         "median_rre_deg_ok": float(np.median([g["rre"] for g, a in zip(got, right) if a]))
                         if any(right) else None,
                         "median_time_s": float(np.median([g["time_s"] for g in got])) if got else None}
    results = {"summary": summary, "per_view": rows, "meta": {
        "views": f"models.data.rgbd seeds {DEV_SEEDS.start}..{DEV_SEEDS.start + args.views - 1} (training range, "
                 "never trained on), 640x480, 200,000-point coloured clouds",
        "model": m.manifest.info(), "variants": {n: VARIANTS[n] for n in names},
        "served_pose": {k: v for k, v in served.items() if not isinstance(v, float) or np.isfinite(v)},
        "criteria": "recall: RMSE < 0.1 m over the cloud points; time: ImageToCloudPipeline._rgb (after decoding)",
        "machine": machine(), "load_average_at_end": load_average(),
        "command": "python bench/i2c_choice_probe.py " + " ".join(sys.argv[1:])}}
    for name, v in summary.items():
        print(f"{name:20s} {v['registered']}/{v['views']}  ok {v['status_ok']} (right {v['status_ok_right']})  "
              f"{v['median_time_s']:.2f} s")
    write_results(results, args.out, plot)


def plot(results: dict[str, Any], path: Path) -> None:
    got = summary_axes(results)
    if got is None:
        return
    fig, ax, s, names = got
    x = np.arange(len(names))
    ax.bar(x - 0.2, [100.0 * s[n]["recall"] for n in names], 0.4, color="tab:blue", label="right (RMSE < 0.1 m)")
    ax.bar(x + 0.2, [100.0 * s[n]["status_ok_right"] / max(1, s[n]["views"]) for n in names], 0.4,
           color="tab:green", label="status ok and right")
    for i, n in enumerate(names):
        ax.text(i, 100.0 * s[n]["recall"] + 1, f"{s[n]['median_time_s']:.2f} s", ha="center", fontsize=7)
    ax.set_xticks(x, names, rotation=15, ha="right", fontsize=8)
    ax.set_ylabel("% of development views")
    ax.set_title(f"RGB-only route matching, pose settings, {s[names[0]]['views']} development views", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
