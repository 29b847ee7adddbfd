"""What the calibration answers say about the trust features: feature sets and escalation, out of fold.

    python bench/calibration_rows.py runs/cal-desc/rows.json    # -> bench/results/calibration_rows.json

Reads the answers `export/calibrate.py --rows-out` saved (training-range pairs only; the file is not
committed, the command that makes it is in its meta). For each feature set (the committed FEATURES, and the
same without the two descriptor features) it fits the calibration's procedure out of fold (5 scene-grouped
folds, logistic + Platt, ``--max-failed-correct`` budget) and reports AUROC, ECE and the two failed rates.
With the committed features it also counts how the hard answers split by escalation: an answer escalated when
its support is in eighths of the K = 8 chains (with K = 3 it can only be in thirds; 1.0 is either).
Nothing here is held out; it is the evidence a feature or budget is chosen on.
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

from bench.common import pyplot, write_results  # noqa: E402
from export.calibrate import scene_group  # noqa: E402
from service.pipeline.trust import (FEATURES, auroc, choose_thresholds, feature_matrix,  # noqa: E402
                                    out_of_fold_confidence, reliability)

DESCRIPTOR_FEATURES = ("descriptor_agreement", "log_descriptor_agreeing")


def support_k(support: float) -> str:
    """'8' (escalated), '3' (first round) or 'either' (support 1.0)."""
    if np.isclose(support, 1.0):
        return "either"
    return "8" if np.isclose(support * 8, round(support * 8)) and not np.isclose(support * 3, round(support * 3)) \
        else "3"


def evaluate(rows: list[dict[str, Any]], names: tuple[str, ...], budget: float, folds: int, l2: float
             ) -> tuple[dict[str, Any], np.ndarray]:
    x = feature_matrix([r["features"] for r in rows], names)
    y = np.array([bool(r["correct"]) for r in rows])
    none = np.array([not r["overlapping"] for r in rows])
    conf, _ = out_of_fold_confidence(x, y.astype(np.float64), [scene_group(r["name"]) for r in rows], folds, l2)
    failed = conf < choose_thresholds(conf, y, budget)["failed"]
    return {"features": list(names), "auroc": auroc(conf, y), "ece": reliability(conf, y)[0],
            "correct_failed": float(failed[y].mean()), "non_overlapping_failed": float(failed[none].mean())}, failed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rows", type=Path, nargs="+", help="--rows-out files of export/calibrate.py")
    ap.add_argument("--max-failed-correct", type=float, default=0.035)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--l2", type=float, default=1e-2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "calibration_rows.json")
    args = ap.parse_args()
    saved = [json.loads(p.read_text()) for p in args.rows]
    rows = [r for s in saved for r in s["rows"]]
    base = tuple(k for k in FEATURES if k not in DESCRIPTOR_FEATURES)
    sets: dict[str, Any] = {}
    sets["committed"], committed_failed = evaluate(rows, tuple(FEATURES), args.max_failed_correct, args.folds,
                                                   args.l2)
    sets["without_descriptor_features"], _ = evaluate(rows, base, args.max_failed_correct, args.folds, args.l2)
    y = np.array([bool(r["correct"]) for r in rows])
    none = np.array([not r["overlapping"] for r in rows])
    k = np.array([support_k(r["features"]["support"]) for r in rows])

    def split(mask: np.ndarray) -> dict[str, int]:
        by_k = {f"support_{v}": int((mask & (k == v)).sum()) for v in ("8", "3", "either")}
        return {"total": int(mask.sum()), **by_k}
    res = {"summary": {"pairs": len(rows), "correct": int(y.sum()), "non_overlapping": int(none.sum()),
                       "feature_sets": sets,
                       "committed_correct_marked_failed": split(y & committed_failed),
                       "committed_non_overlapping_not_failed": split(none & ~committed_failed)},
           "meta": {"rows": [str(p) for p in args.rows], "collected_by": [s["meta"].get("command") for s in saved],
                    "max_failed_correct": args.max_failed_correct, "folds": args.folds, "l2": args.l2,
                    "command": "python bench/calibration_rows.py " + " ".join(sys.argv[1:])}}
    print(json.dumps(res["summary"], indent=1))
    write_results(res, args.out, plot)


def plot(res: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    sets = res["summary"]["feature_sets"]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    for i, (name, s) in enumerate(sets.items()):
        ax.bar([i - 0.2, i + 0.2], [s["correct_failed"], s["non_overlapping_failed"]], width=0.38,
               color=["tab:red", "tab:blue"], label=["correct marked failed", "non-overlapping marked failed"]
               if i == 0 else None)
        ax.text(i, 1.02, f"AUROC {s['auroc']:.3f}", ha="center", fontsize=8)
    ax.set_xticks(range(len(sets)), [n.replace("_", " ") for n in sets], fontsize=8)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("share (out of fold)")
    ax.legend(fontsize=7, loc="center right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
