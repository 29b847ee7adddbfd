"""ICP ablation: point-to-point vs point-to-plane refinement of the RGB-D image-to-cloud answers.

    python bench/icp_methods.py --threads 1          # -> bench/results/icp_methods.json and .png

Point-to-plane was adopted after looking at the failures of bench/image_to_cloud.py's 40 synthetic views
(TEST_SEEDS[0:40]); this script measures both methods on those views and on 40 fresh ones (TEST_SEEDS[40:80])
that played no part in the choice, so the gain that carries over can be told from the selection effect.
Views and clouds from bench/image_to_cloud.synthetic_cases; the pipeline runs in process (no HTTP),
everything else identical between the two methods (same model, calibration, seeds).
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

from bench.common import machine, pyplot, write_results  # noqa: E402
from bench.image_to_cloud import pose_errors, synthetic_cases  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402
from service.pipeline.image_to_cloud import ImageToCloudPipeline  # noqa: E402
from service.pipeline.pose import ICP_METHODS  # noqa: E402

GROUPS = {"views_0_39 (method chosen on these)": (0, 40), "views_40_79 (fresh)": (40, 80)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=ROOT / "artifacts" / "diffreg-pc2pc-0.2.0")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cloud-points", type=int, default=200_000)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "icp_methods.json")
    args = ap.parse_args()
    rigid = RegistrationPipeline.load(args.model_dir, args.threads)
    pipe = ImageToCloudPipeline(rigid)
    res: dict[str, Any] = {"groups": {}, "per_view": []}
    for group, (lo, hi) in GROUPS.items():
        cases = synthetic_cases(hi - lo, 640, 480, args.cloud_points, start=lo)
        res["groups"][group] = {}
        for method in ICP_METHODS:
            rigid.config["pose"]["icp_method"] = method
            rmse, ms = [], []
            for c in cases:
                r = pipe.register(c["image"], c["cloud"], c["k"], c["depth"], c["depth_scale"])
                e = pose_errors(r.transformation, c["gt"], c["cloud"])
                rmse.append(e["rmse"])
                ms.append(r.timings_ms.get("refine", 0.0))
                res["per_view"].append({"group": group, "seed": c["seed"], "method": method, **e, "refine_ms": ms[-1]})
            a = np.array(rmse)
            res["groups"][group][method] = {"views": len(a), "recall": float((a < 0.1).mean()),
                                            "median_rmse_m": float(np.median(a)),
                                            "median_refine_ms": float(np.median(ms))}
            print(group, method, res["groups"][group][method], flush=True)
    res["meta"] = {"model": rigid.manifest.model_name, "version": rigid.manifest.version, "ort_threads": args.threads,
                   "machine": machine(), "command": "python bench/icp_methods.py " + " ".join(sys.argv[1:]),
                   "criteria": "recall: RMSE < 0.1 m over the cloud points (bench/image_to_cloud.py's)",
                   "time": time.strftime("%Y-%m-%d")}
    write_results(res, args.out, plot)


def plot(res: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    groups = list(res["groups"])
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for k, method in enumerate(ICP_METHODS):
        x = np.arange(len(groups)) + k * 0.38
        axes[0].bar(x, [res["groups"][g][method]["recall"] * 100 for g in groups], 0.38, label=method)
        axes[1].bar(x, [res["groups"][g][method]["median_rmse_m"] * 1000 for g in groups], 0.38, label=method)
    for ax, label in zip(axes, ("recall, RMSE < 0.1 m (%)", "median RMSE (mm)")):
        ax.set_xticks(np.arange(len(groups)) + 0.19, [g.split(" ")[0] for g in groups])
        ax.set_ylabel(label)
    axes[0].legend(fontsize=8)
    fig.suptitle("RGB-D image-to-cloud: ICP method")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
