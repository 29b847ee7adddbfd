"""Should mode=image_to_cloud with depth take the rigid mode's second look? Measured on development views.

    python bench/rgbd_second_look.py          # -> bench/results/rgbd_second_look.json

The rigid pipeline's opt-in second look (DIFFREG_SECOND_LOOK=swap: an answer that is not `ok` gets a second
pass, the target registered to the source at 768 superpoints, and the more confident answer is kept) lifted
low-overlap rigid recall by 5 points held out. Here the same switch on depth frames
(``ImageToCloudPipeline.second_look``): each view registered without it and with it (K = 3 and escalation, as
served). Views as bench/rgbd_hypotheses.py: models.data.rgbd.TRAIN_SEEDS[90000:90120] by default, which no model
here trained on and which are not the benchmark's; ``--seeds test --first 80`` runs held-out views instead (the
benchmark's fresh ones), for a check once the choice is made. Recall: RMSE < 0.1 m over the cloud points.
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
from bench.image_to_cloud import RMSE_MAX, add_view_arguments, pose_errors, view_cases  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402
from service.pipeline.image_to_cloud import ImageToCloudPipeline  # noqa: E402

CONFIGS = ("off", "swap")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_view_arguments(ap, seeds="train", first=90_000, threads=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "rgbd_second_look.json")
    args = ap.parse_args()
    rigid = RegistrationPipeline.load(args.model_dir, args.threads)
    rigid.second_look = "swap"
    pipe = ImageToCloudPipeline(rigid)
    cases, views = view_cases(args)
    per_view: list[dict[str, Any]] = []
    for i, c in enumerate(cases):
        row: dict[str, Any] = {"seed": c["seed"], "overlap": round(float(c["overlap"]), 4)}
        for name in CONFIGS:
            pipe.second_look = name == "swap"
            t0 = time.perf_counter()
            r = pipe.register(c["image"], c["cloud"], c["k"], c["depth"], c["depth_scale"])
            dt = time.perf_counter() - t0
            e = pose_errors(r.transformation, c["gt"], c["cloud"])
            row[name] = {"rmse_m": round(e["rmse"], 5), "ok": bool(e["rmse"] < RMSE_MAX), "time_s": round(dt, 3),
                         "status": r.status, "second_look": "second_look" in r.timings_ms}
        per_view.append(row)
        print(f"[{i + 1}/{len(cases)}] {c['name']} ov={c['overlap']:.2f} " +
              " ".join(f"{n}: {row[n]['rmse_m']:.3f} m {row[n]['time_s']:.2f} s {row[n]['status']}" for n in CONFIGS),
              flush=True)
    summary = {}
    ok0 = np.array([v["off"]["ok"] for v in per_view])
    for name in CONFIGS:
        ok = np.array([v[name]["ok"] for v in per_view])
        summary[name] = {"views": len(ok), "registered": int(ok.sum()), "recall": round(float(ok.mean()), 4),
                         "median_time_s": float(np.median([v[name]["time_s"] for v in per_view])),
                         "gained_vs_off": int((ok & ~ok0).sum()), "lost_vs_off": int((~ok & ok0).sum()),
                         "second_look_ran": int(sum(v[name]["second_look"] for v in per_view)),
                         "right_failed": int(sum(v[name]["ok"] and v[name]["status"] == "failed" for v in per_view)),
                         "wrong_ok": int(sum(not v[name]["ok"] and v[name]["status"] == "ok" for v in per_view))}
        print(name, summary[name])
    meta = run_meta(rigid.manifest, views=views, ort_threads=args.threads, criteria=f"RMSE < {RMSE_MAX} m over the cloud points")
    write_results({"summary": summary, "per_view": per_view, "meta": meta}, args.out)


if __name__ == "__main__":
    main()
