"""Are the RGB-only route's near misses a local-minimum problem of the photometric refinement? (issue #5)

    python bench/i2c_near_miss_probe.py --choice bench/results/i2c_choice_probe-120-0.2.5.json \
        --model-dir runs/diffreg-i2c-0.2.5
        # -> bench/results/i2c_near_miss_probe.json (no plot: a table of a few dozen views)

Takes the development views where a variant of ``bench/i2c_choice_probe.py`` (``--variant``, default ``served``)
answered a near miss (RMSE >= 0.1 m but rotation error < ``--max-rre`` degrees), re-runs the route on them with the
pose settings of that results file (its ``meta.variants`` entry over the model's manifest) and, for the answer and
for the ground-truth pose, reports how much of the image the cloud's colours explain (``explained``, the R^2 that
the route's status and choice use) at the pose as given and after one full refinement from it. If the truth
explains more than the answer, the refinement stopped in a local minimum of a cost whose better minimum is the
truth's: a search around the answer can find it. If not, the image cannot tell the two apart.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import load_average, machine, write_results  # noqa: E402
from bench.i2c_choice_probe import DEV_SEEDS  # noqa: E402
from bench.image_to_cloud import pose_errors, synthetic_cases  # noqa: E402


def main() -> None:
    import cv2

    from service.pipeline.image_to_cloud import I2CModel, ImageToCloudPipeline
    from service.pipeline.photometric import PHOTOMETRIC_DEFAULTS, refine_photometric

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--choice", type=Path, required=True, help="a bench/i2c_choice_probe.py results file")
    ap.add_argument("--variant", default="served")
    ap.add_argument("--model-dir", type=Path, required=True, help="the model that results file ran")
    ap.add_argument("--max-rre", type=float, default=25.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "i2c_near_miss_probe.json")
    args = ap.parse_args()
    choice = json.loads(args.choice.read_text())
    near = {v["name"] for v in choice["per_view"]
            if v[args.variant]["rmse"] >= 0.1 and v[args.variant]["rre"] < args.max_rre}
    cv2.setNumThreads(1)
    m = I2CModel.load(args.model_dir, args.threads)
    m.pose_cfg = {**m.pose_cfg, **choice["meta"]["variants"][args.variant]}
    pipe = ImageToCloudPipeline(None, m)
    # every view of that run is generated, not only the near misses: the clouds are resampled by one generator
    # running through the views in order, so only the whole sequence gives the clouds the probe saw
    cases = [c for c in synthetic_cases(len(choice["per_view"]), 640, 480, 200_000, start=0, seeds=DEV_SEEDS)
             if c["name"] in near]
    rows: list[dict[str, Any]] = []
    for c in cases:
        colors = c["cloud_colors"].astype(np.float64) / 255.0
        r = pipe._rgb(c["image"], c["cloud"], c["k"], None, 0, 3, lambda *a: None, colors)
        img, k = c["image"].astype(np.float32) / 255.0, c["k"].matrix()
        row: dict[str, Any] = {"name": c["name"], "answer": pose_errors(r.transformation, c["gt"], c["cloud"])}
        for label, t in (("answer", r.transformation), ("truth", c["gt"])):
            given = refine_photometric(t, img, k, c["cloud"], colors, cv2, photometric_widths=[320],
                                       photometric_iterations=0)
            refined = refine_photometric(t, img, k, c["cloud"], colors, cv2, **PHOTOMETRIC_DEFAULTS)
            row[label + "_explained"] = given.explained
            row[label + "_refined_explained"] = refined.explained
            row[label + "_refined"] = pose_errors(refined.transformation, c["gt"], c["cloud"])
        rows.append(row)
        print(f"{c['name']} rmse {row['answer']['rmse']:.3f} rre {row['answer']['rre']:.1f}  explained: answer "
              f"{row['answer_explained']:.3f} -> {row['answer_refined_explained']:.3f}, truth "
              f"{row['truth_explained']:.3f} -> {row['truth_refined_explained']:.3f}", flush=True)
    gap = np.array([r["truth_refined_explained"] - r["answer_refined_explained"] for r in rows])
    summary = {"near_misses": len(rows), "truth_explains_more": int((gap > 0.005).sum()),
               "about_equal": int((np.abs(gap) <= 0.005).sum()), "answer_explains_more": int((gap < -0.005).sum()),
               "refined_answer_right": int(sum(r["answer_refined"]["rmse"] < 0.1 for r in rows)),
               "truth_stays_right": int(sum(r["truth_refined"]["rmse"] < 0.1 for r in rows))}
    print(summary)
    write_results({"summary": summary, "per_view": rows, "meta": {
        "views": f"the near misses (RMSE >= 0.1 m, RRE < {args.max_rre} degrees) of {args.choice.name}, variant "
                 f"{args.variant}", "model": m.manifest.info(), "pose": choice["meta"]["variants"][args.variant],
        "criteria": "explained: R^2 of the image colours at the visible cloud points (320 px, z-buffered) after a "
                    "per-channel gain / offset fit; refined: one refine_photometric with the served defaults; "
                    "about equal: within 0.005",
        "machine": machine(), "load_average_at_end": load_average(),
        "command": "python bench/i2c_near_miss_probe.py " + " ".join(sys.argv[1:])}}, args.out)


if __name__ == "__main__":
    main()
