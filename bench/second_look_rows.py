"""The second look's decision and its report calibration, studied on saved rows (no pipeline run).

    python bench/second_look_rows.py --rows runs/cal-sl2/rows-50000.json runs/cal-sl2/rows-50400.json \
        --held-out bench/results/trust-second-look.json     # -> bench/results/second_look_rows.json

Rows: ``export/calibrate.py --second-look swap --rows-out`` (training-range pairs) and, held out,
``bench/trust.py --second-look swap`` (its TEST_SEEDS pairs); both keep every pass of each request
(models.data.trust_pairs.pass_looks): its trust features, calibration.json's confidence, whether its pose is right
and how far it lies from the first pass's. For each rule, replayed on those passes:

  * decision margin m: the second pass answers when its confidence beats the first's by more than m (served: 0);
  * report features: the calibration that reports the answer (calibration-second-look.json) fit on the answers'
    trust features alone (served), or with three more that say what the second look saw: ``taken`` (the second
    pass answers), ``other_confidence`` (the confidence of the pass that does not answer; the answer's own when
    only one ran) and ``disagree`` (both ran and their poses differ by >= 15 deg or >= 0.3 m).

The report calibration is fit as export/calibrate.py fits it (Calibration.fit: logistic + Platt on out-of-fold
logits by scene, the failed threshold at --max-failed-correct of the out-of-fold correct answers) on the
training rows, and then
judged on the held-out rows: answers right, AUROC, ECE, the share of right answers and of non-overlapping pairs
that come back failed (targets <= 5 %, >= 90 %).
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

from bench.common import write_results  # noqa: E402
from export.calibrate import scene_group  # noqa: E402
from service.pipeline.trust import (FEATURES, Calibration, auroc, feature_matrix,  # noqa: E402
                                    out_of_fold_confidence, reliability)

LOOK_FEATURES = ("taken", "other_confidence", "disagree")


def replay(row: dict[str, Any], margin: float) -> dict[str, Any]:
    """One request's answer under decision margin ``margin``: {"correct", "features" (trust + LOOK_FEATURES)}."""
    looks = row["looks"]
    a = looks[0]
    b = looks[1] if len(looks) > 1 else None
    taken = b is not None and (b["confidence"] or 0.0) > (a["confidence"] or 0.0) + margin
    answer, other = (b, a) if taken else (a, b if b is not None else a)
    disagree = b is not None and (b["rot_to_first_deg"] >= 15.0 or b["move_to_first_m"] >= 0.3)
    return {"correct": bool(answer["correct"]), "features": {
        **answer["features"], "taken": float(taken), "other_confidence": float(other["confidence"] or 0.0),
        "disagree": float(disagree)}}


def judge(conf: np.ndarray, y: np.ndarray, none: np.ndarray, failed: float) -> dict[str, Any]:
    ece, _ = reliability(list(conf), list(y))
    return {"correct": int(y.sum()), "auroc": round(auroc(list(conf), list(y)), 4), "ece": round(ece, 4),
            "failed_rate_correct": round(float(np.mean(conf[y] < failed)), 4),
            "failed_rate_non_overlapping": round(float(np.mean(conf[none] < failed)), 4) if none.any() else None}


def study(train: list[dict], held: list[dict], margin: float, names: tuple[str, ...], budget: float,
          folds: int, l2: float) -> dict[str, Any]:
    tr = [replay(r, margin) for r in train]
    y = np.array([t["correct"] for t in tr])
    groups = [scene_group(r["name"]) for r in train]
    cal = Calibration.fit([t["features"] for t in tr], y, {}, groups=groups, folds=folds, l2=l2,
                          max_failed_correct=budget, names=names)
    failed = cal.thresholds["failed"]
    # the same out-of-fold confidences the fit read its threshold from (as export/calibrate.py's trade-off)
    oof, _ = out_of_fold_confidence(feature_matrix([t["features"] for t in tr], names), y.astype(np.float64),
                                    groups, folds, l2)
    out: dict[str, Any] = {"failed_threshold": failed,
                           "training_out_of_fold": judge(oof, y, np.array([not r["overlapping"] for r in train]),
                                                         failed)}
    if held:
        ho = [replay(r, margin) for r in held]
        conf = np.array([cal.confidence(t["features"]) for t in ho])
        out["held_out"] = judge(conf, np.array([t["correct"] for t in ho]),
                                np.array([not r["overlapping"] for r in held]), failed)
        out["held_out"]["second_pass_answers"] = int(sum(t["features"]["taken"] for t in ho))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=Path, nargs="+", required=True, help="export/calibrate.py --rows-out files")
    ap.add_argument("--held-out", type=Path, default=None, help="bench/trust.py --second-look JSON")
    ap.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3])
    ap.add_argument("--max-failed-correct", type=float, default=0.035)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--l2", type=float, default=1e-2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "second_look_rows.json")
    args = ap.parse_args()
    train = [r for p in args.rows for r in json.loads(p.read_text())["rows"]]
    held = json.loads(args.held_out.read_text())["rows"] if args.held_out else []
    for name, rows in (("--rows", train), ("--held-out", held)):
        if any("looks" not in r for r in rows):
            sys.exit(f"{name}: rows without 'looks' (collect them with --second-look swap)")
    sets = {"trust features": FEATURES, "trust + look features": FEATURES + LOOK_FEATURES}
    results: dict[str, Any] = {"rules": {}}
    for m in args.margins:
        for label, names in sets.items():
            key = f"margin {m:g}, {label}"
            results["rules"][key] = study(train, held, m, names, args.max_failed_correct, args.folds, args.l2)
            print(key, json.dumps(results["rules"][key]), flush=True)
    results["meta"] = {"training_rows": len(train), "held_out_rows": len(held), "rows": [str(p) for p in args.rows],
                       "held_out": str(args.held_out) if args.held_out else None,
                       "max_failed_correct": args.max_failed_correct, "folds": args.folds, "l2": args.l2,
                       "command": "python bench/second_look_rows.py " + " ".join(sys.argv[1:])}
    write_results(results, args.out)


if __name__ == "__main__":
    main()
