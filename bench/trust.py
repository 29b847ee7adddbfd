"""Trust: is `confidence` calibrated, does it separate right from wrong, are unregistrable pairs `failed`?

    python bench/trust.py                      # -> bench/results/trust.json, bench/results/trust.png

Held-out synthetic pairs (TEST_SEEDS, offset past the pairs bench/rigid.py uses), 20 % of them
deliberately non-overlapping (two different scenes). For diffreg: AUROC of `confidence` for "this answer is
correct" (RRE < 15 deg, RTE < 0.3 m), expected calibration error (10 bins) and the reliability diagram, the
rate of `failed` on non-overlapping pairs and on correct answers, and whether issue #9's targets are met
(summary.targets). Reference in the same run: Open3D FPFH + RANSAC + ICP, with its `fitness` and (negated)
`inlier_rmse` scored the same way for its own answers.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from rigid import run_open3d  # noqa: E402

from bench.common import add_pipeline_switches  # noqa: E402

from models.data.synthetic import TEST_SEEDS  # noqa: E402
from models.data.trust_pairs import is_correct, pass_looks, record_passes, trust_pairs  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402
from service.pipeline.trust import auroc, reliability  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR, help="default: the service's")
    ap.add_argument("--pairs", type=int, default=500)
    ap.add_argument("--non-overlap", type=float, default=0.2)
    ap.add_argument("--seed-offset", type=int, default=600, help="first TEST_SEEDS scene, relative")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-open3d", action="store_true")
    add_pipeline_switches(ap)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "trust.json")
    args = ap.parse_args()
    pipe = RegistrationPipeline.load(args.model_dir, threads=args.threads)
    pipe.one_shot, pipe.second_look = args.one_shot, args.second_look
    if pipe.calibration is None:
        sys.exit(f"{args.model_dir} has no calibration.json: run export/calibrate.py first")
    if pipe.calibration_mismatch():
        print(f"warning: {pipe.calibration_mismatch()}", flush=True)
    o3d = None if args.no_open3d else run_open3d(icp=True)
    pairs = trust_pairs(range(TEST_SEEDS.start + args.seed_offset, TEST_SEEDS.stop), args.pairs, args.non_overlap,
                        np.random.default_rng(11))
    rows: list[dict[str, Any]] = []
    passes = record_passes(pipe)
    for k, p in enumerate(pairs):
        passes.clear()
        r = pipe.register(p["src"], p["ref"], seed=0)
        row = {"name": p["name"], "overlapping": p["overlapping"], "overlap": round(p["overlap"], 4),
               "correct": is_correct(r.transformation, p["gt"]), "confidence": r.confidence, "status": r.status,
               "estimated_overlap": r.estimated_overlap, "fitness": r.fitness, "ambiguity": r.ambiguity,
               "trust_features": {k: round(v, 6) for k, v in r.trust_features.items()}}
        if pipe.second_look:
            row["second_look"], row["looks"] = r.second_look, pass_looks(passes, p["gt"])
        if o3d is not None:
            o = o3d(p)
            row["open3d"] = {"correct": is_correct(o["T"], p["gt"]), "fitness": o["fitness"],
                             "inlier_rmse": o["inlier_rmse"]}
        rows.append(row)
        print(f"[{k + 1}/{len(pairs)}] {p['name']} ov={p['overlap']:.2f} correct={row['correct']} "
              f"conf={r.confidence:.2f} {r.status}" + (f"  o3d correct={row['open3d']['correct']} "
                                                      f"fit={row['open3d']['fitness']:.2f}" if o3d else ""), flush=True)
    y = [r["correct"] for r in rows]
    conf = [r["confidence"] for r in rows]
    ece, table = reliability(conf, y)
    none = [r for r in rows if not r["overlapping"]]
    good = [r for r in rows if r["correct"]]
    summary: dict[str, Any] = {
        "pairs": len(rows), "non_overlapping": len(none), "diffreg_correct": sum(y),
        "auroc_confidence": auroc(conf, y), "auroc_diffreg_fitness": auroc([r["fitness"] for r in rows], y),
        "ece_10_bins": ece, "reliability": table,
        "failed_rate_non_overlapping": float(np.mean([r["status"] == "failed" for r in none])) if none else None,
        "failed_rate_correct": float(np.mean([r["status"] == "failed" for r in good])) if good else None,
        "status_counts": {s: sum(r["status"] == s for r in rows) for s in ("ok", "uncertain", "failed")},
        "thresholds": pipe.calibration.thresholds}
    if o3d is not None:
        yo = [r["open3d"]["correct"] for r in rows]
        summary["open3d"] = {"correct": sum(yo), "auroc_fitness": auroc([r["open3d"]["fitness"] for r in rows], yo),
                             "auroc_neg_inlier_rmse": auroc([-r["open3d"]["inlier_rmse"] for r in rows], yo)}
    summary["targets"] = targets(summary)
    res = {"summary": summary, "rows": rows,
           "meta": {"model": pipe.manifest.model_name, "version": pipe.manifest.version,
                    "calibration": pipe.calibration.meta,
                    "second_look_calibration": getattr(pipe.second_look_calibration, "meta", None)
                    if pipe.second_look else None, "machine": f"{platform.machine()}",
                    "command": "python bench/trust.py " + " ".join(sys.argv[1:])}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    plot(res, args.out.with_suffix(".png"))
    print(json.dumps({k: v for k, v in summary.items() if k != "reliability"}, indent=1))
    print(f"wrote {args.out}")


def targets(s: dict[str, Any]) -> dict[str, bool | None]:
    """Issue #9's acceptance criteria, each True / False (None where this run cannot tell, e.g. --no-open3d)."""
    o3d = s.get("open3d")
    fn, fc = s["failed_rate_non_overlapping"], s["failed_rate_correct"]
    return {"auroc_confidence >= 0.95": s["auroc_confidence"] >= 0.95,
            "auroc_confidence > open3d auroc_fitness":
                None if o3d is None else s["auroc_confidence"] > o3d["auroc_fitness"],
            "failed_rate_non_overlapping >= 0.90": None if fn is None else fn >= 0.90,
            "failed_rate_correct <= 0.05": None if fc is None else fc <= 0.05,
            "ece_10_bins <= 0.05": s["ece_10_bins"] <= 0.05}


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    s = res["summary"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    t = s["reliability"]
    a.plot([0, 1], [0, 1], "k--", lw=0.8)
    a.plot([r["confidence"] for r in t], [r["accuracy"] for r in t], "o-", label=f"diffreg (ECE {s['ece_10_bins']:.3f})")
    a.set_xlabel("confidence")
    a.set_ylabel("share correct")
    a.set_title("reliability diagram")
    a.legend(fontsize=8)
    rows = res["rows"]
    c_ok = [r["confidence"] for r in rows if r["correct"]]
    c_bad = [r["confidence"] for r in rows if not r["correct"] and r["overlapping"]]
    c_none = [r["confidence"] for r in rows if not r["overlapping"]]
    b.hist([c_ok, c_bad, c_none], bins=20, range=(0, 1), stacked=True,
           label=["correct", "wrong (overlapping)", "no overlap"])
    for k, v in s["thresholds"].items():
        b.axvline(v, color="k", lw=0.8, ls=":")
    b.set_xlabel("confidence")
    b.set_title(f"AUROC {s['auroc_confidence']:.3f}" +
                (f" (Open3D fitness {s['open3d']['auroc_fitness']:.3f})" if "open3d" in s else ""))
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
