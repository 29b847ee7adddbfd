"""Ablation: the RGB-D answer checked against the depth frame's own view (service.pipeline.visibility) or not.

    python bench/rgbd_visibility.py --seeds train --first 90000 --views 120   # development views (chosen on)
    python bench/rgbd_visibility.py --seeds test --first 80 --views 120       # held-out views no choice saw

The check (``ImageToCloudPipeline.visibility``; off by default, because of this ablation's held-out runs): shift the camera along the direction the depth
frame's surfaces constrain least, keep the shift the camera's view supports best (cloud points on the measured
depth, minus 10 x those in front of it), and take it (with or without ICP) when it beats the answer by 2 % of
the points scored. Its constants were chosen on TRAIN_SEEDS[90000:90120] and TEST_SEEDS[40:80] (the fresh views
of bench/icp_methods.py); TEST_SEEDS[80:...] took no part. Both settings run the same views with the same
model, calibration and seeds, in process (no HTTP); recall is RMSE < 0.1 m over the cloud points, as in
bench/image_to_cloud.py.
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

from bench.common import pyplot, run_meta, write_results  # noqa: E402
from bench.image_to_cloud import RMSE_MAX, add_view_arguments, pose_errors, view_cases  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402
from service.pipeline.image_to_cloud import ImageToCloudPipeline  # noqa: E402

SETTINGS = {"without": False, "with": True}


def summarise(per_view: list[dict[str, Any]]) -> dict[str, Any]:
    ok = {k: np.array([v[k]["ok"] for v in per_view]) for k in SETTINGS}
    out: dict[str, Any] = {}
    for k in SETTINGS:
        out[k] = {"views": len(per_view), "registered": int(ok[k].sum()), "recall": round(float(ok[k].mean()), 4),
                  "median_time_s": round(float(np.median([v[k]["time_s"] for v in per_view])), 3),
                  "ok_status_right": int(sum(v[k]["ok"] for v in per_view if v[k]["status"] == "ok")),
                  "ok_status": int(sum(v[k]["status"] == "ok" for v in per_view))}
    out["gained"] = int((ok["with"] & ~ok["without"]).sum())
    out["lost"] = int((~ok["with"] & ok["without"]).sum())
    out["moved"] = int(sum(v["with"]["shift_m"] > 0 for v in per_view))
    out["median_check_ms"] = round(float(np.median([v["with"]["check_ms"] for v in per_view])), 1)
    return out


def plot(results: dict[str, Any], path: Path) -> None:
    """Per view: RMSE with the check against RMSE without (log-log); points below the diagonal improved."""
    plt = pyplot()
    if plt is None:
        return
    a = np.array([max(v["without"]["rmse_m"], 1e-4) for v in results["per_view"]])
    b = np.array([max(v["with"]["rmse_m"], 1e-4) for v in results["per_view"]])
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.scatter(a, b, s=12)
    lim = (1e-4, max(a.max(), b.max()) * 2)
    ax.plot(lim, lim, color="grey", lw=1)
    ax.axvline(RMSE_MAX, color="red", ls="--", lw=1)
    ax.axhline(RMSE_MAX, color="red", ls="--", lw=1)
    ax.set(xscale="log", yscale="log", xlim=lim, ylim=lim, xlabel="RMSE without the check (m)",
           ylabel="RMSE with the check (m)")
    ax.set_title(f"RGB-D visibility check\n{results['meta']['views']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_view_arguments(ap, seeds="test", first=80, threads=1)
    ap.add_argument("--out", type=Path, default=None, help="default bench/results/rgbd_visibility-<seeds><first>.json")
    args = ap.parse_args()
    pipe = ImageToCloudPipeline(RegistrationPipeline.load(args.model_dir, args.threads))
    cases, views = view_cases(args)
    per_view: list[dict[str, Any]] = []
    for i, c in enumerate(cases):
        row: dict[str, Any] = {"seed": int(c["seed"]), "overlap": round(float(c["overlap"]), 4)}
        for name, on in SETTINGS.items():
            pipe.visibility = on
            t0 = time.perf_counter()
            r = pipe.register(c["image"], c["cloud"], c["k"], c["depth"], c["depth_scale"])
            dt = time.perf_counter() - t0
            e = pose_errors(r.transformation, c["gt"], c["cloud"])
            row[name] = {"rmse_m": round(e["rmse"], 5), "rre_deg": round(e["rre"], 3), "rte_m": round(e["rte"], 4),
                         "ok": bool(e["rmse"] < RMSE_MAX), "status": r.status, "time_s": round(dt, 3),
                         "shift_m": round(r.visibility_shift_m or 0.0, 4),
                         "check_ms": r.timings_ms.get("polish", 0.0)}
        per_view.append(row)
        print(f"[{i + 1}/{len(cases)}] {c['name']} ov={c['overlap']:.2f} "
              + " ".join(f"{k}: {row[k]['rmse_m']:.3f} m {row[k]['status']}" for k in SETTINGS)
              + f" shift {row['with']['shift_m']:.2f} m", flush=True)
    summary = summarise(per_view)
    print(summary)
    meta = run_meta(pipe.rigid.manifest, views=views, ort_threads=args.threads,
                    criteria=f"RMSE < {RMSE_MAX} m over the cloud points")
    out = args.out or ROOT / "bench" / "results" / f"rgbd_visibility-{args.seeds}{args.first}.json"
    write_results({"summary": summary, "per_view": per_view, "meta": meta}, out, plot)


if __name__ == "__main__":
    main()
