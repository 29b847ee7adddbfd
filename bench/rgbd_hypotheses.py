"""How many DDIM chains (K) mode=image_to_cloud should run on a depth frame, chosen on development views.

    python bench/rgbd_hypotheses.py          # -> bench/results/rgbd_hypotheses.json

Views: synthetic RGB-D samples models.data.rgbd.TRAIN_SEEDS[90000:90120] (640x480, 200 k-point clouds, as
bench/image_to_cloud.py makes them). No model here trained on them (the rigid model never sees RGB-D views,
the RGB-only model trains on the first scenes of the range), and they are not the benchmark's held-out
TEST_SEEDS, so choosing K here does not tune it to the benchmark. For each view and each K the pipeline runs
in process (no HTTP); recall is RMSE < 0.1 m over the cloud points, time the pipeline's wall time.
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

from bench.common import run_meta, write_results  # noqa: E402
from bench.image_to_cloud import RMSE_MAX, pose_errors, synthetic_cases  # noqa: E402
from models.data.rgbd import TRAIN_SEEDS  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402
from service.pipeline.image_to_cloud import ImageToCloudPipeline  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR)
    ap.add_argument("--hypotheses", type=int, nargs="+", default=[3, 6])
    ap.add_argument("--first", type=int, default=90_000, help="first view: TRAIN_SEEDS[first]")
    ap.add_argument("--views", type=int, default=120)
    ap.add_argument("--threads", type=int, default=2, help="the service's ORT threads")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "rgbd_hypotheses.json")
    args = ap.parse_args()
    pipe = ImageToCloudPipeline(RegistrationPipeline.load(args.model_dir, args.threads))
    cases = synthetic_cases(args.views, 640, 480, 200_000, start=args.first, seeds=TRAIN_SEEDS)
    per_view: list[dict[str, Any]] = []
    for i, c in enumerate(cases):
        row: dict[str, Any] = {"seed": c["seed"], "overlap": round(float(c["overlap"]), 4)}
        for k in args.hypotheses:
            t0 = time.perf_counter()
            r = pipe.register(c["image"], c["cloud"], c["k"], c["depth"], c["depth_scale"], num_hypotheses=k)
            dt = time.perf_counter() - t0
            e = pose_errors(r.transformation, c["gt"], c["cloud"])
            row[f"K{k}"] = {"rmse_m": round(e["rmse"], 5), "ok": bool(e["rmse"] < RMSE_MAX), "time_s": round(dt, 3)}
        per_view.append(row)
        print(f"[{i + 1}/{len(cases)}] {c['name']} ov={c['overlap']:.2f} " +
              " ".join(f"K{k}: {row[f'K{k}']['rmse_m']:.3f} m {row[f'K{k}']['time_s']:.2f} s" for k in args.hypotheses),
              flush=True)
    base = f"K{args.hypotheses[0]}"
    summary = {}
    for k in args.hypotheses:
        key = f"K{k}"
        ok = np.array([v[key]["ok"] for v in per_view])
        ok0 = np.array([v[base]["ok"] for v in per_view])
        summary[key] = {"views": len(ok), "registered": int(ok.sum()), "recall": float(ok.mean()),
                        "median_time_s": float(np.median([v[key]["time_s"] for v in per_view])),
                        f"gained_vs_{base}": int((ok & ~ok0).sum()), f"lost_vs_{base}": int((~ok & ok0).sum())}
        print(key, summary[key])
    meta = run_meta(pipe.rigid.manifest, views=f"models.data.rgbd.TRAIN_SEEDS[{args.first}:{args.first + args.views}]",
                    ort_threads=args.threads, criteria=f"RMSE < {RMSE_MAX} m over the cloud points")
    write_results({"summary": summary, "per_view": per_view, "meta": meta}, args.out)


if __name__ == "__main__":
    main()
