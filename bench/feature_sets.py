"""Patch feature sets (and model sizes) side by side: training curves and matching quality of models that
differ in ``preprocess.features`` ("ppf", mirror-invariant; "oriented", not) or in width and depth, from files
other commands wrote.

    python bench/feature_sets.py      # the committed A/B -> bench/results/feature_sets.json and .png

Each ``--arm NAME TRAIN_LOG TUNING_JSON`` is one model: its training log (``runs/<name>/log.jsonl`` of
``models.train``) and the ``bench/nonrigid_tuning.py`` result of its export; the row kept is the served
post-processing (consistency filter + anchor refinement at threshold 0.05). This script measures nothing
itself: it lines the arms up, so a difference in the table is one the two source commands measured.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import pyplot, write_results  # noqa: E402

RES = ROOT / "bench" / "results"
# (name, training log, tuning result, steps before the log's first: a continued run's log counts from 0 again)
DEFAULT_ARMS = [
    ("ppf, from scratch", RES / "feature-ab-ppf.train-log.jsonl", RES / "nonrigid-tuning-ab-ppf-60.json", 0),
    ("oriented, from scratch", RES / "feature-ab-oriented.train-log.jsonl", RES / "nonrigid-tuning-ab-oriented-60.json",
     0),
    ("oriented, continued", RES / "feature-or-cont.train-log.jsonl", RES / "nonrigid-tuning-or-cont-60.json", 3000),
    ("oriented, from rigid 0.2.0 (non-rigid steps)", RES / "feature-or-rigidinit.train-log.jsonl",
     RES / "nonrigid-tuning-or-rigidinit-60.json", 0),
    ("ppf, continued", RES / "feature-ppf-cont.train-log.jsonl", RES / "nonrigid-tuning-ppf-cont-60.json", 3000),
    ("oriented, continued twice (candidate 0.3.0)", RES / "feature-or-cont2.train-log.jsonl",
     RES / "nonrigid-tuning-or-cont2-60.json", 8000),
    ("oriented, 3000 more at lr 4e-4 (not kept)", RES / "feature-or-cont3.train-log.jsonl",
     RES / "nonrigid-tuning-or-cont3-60.json", 13000),
    # model size: 2.3 M parameters instead of 0.85 M (models.train --set backbone.feat_dim=144 denoiser.feat_dim=144
    # backbone.hidden_dim=96 and six backbone blocks instead of four), otherwise the "oriented" arms' commands
    ("oriented, 2.7x parameters, from scratch", RES / "feature-or-big.train-log.jsonl",
     RES / "nonrigid-tuning-or-big-60.json", 0),
    ("oriented, 2.7x parameters, continued", RES / "feature-or-big-cont.train-log.jsonl",
     RES / "nonrigid-tuning-or-big-cont-60.json", 3000),
]
SPLITS = ("4dmatch", "4dlomatch")


def served_row(tuning: dict[str, Any]) -> dict[str, Any]:
    """The tuning row of the served post-processing (consistency + refinement) at the lowest threshold."""
    rows = [r for r in tuning["rows"] if r.get("consistency") and r.get("refine")]
    if not rows:
        raise SystemExit("tuning file has no consistency + refine row")
    return min(rows, key=lambda r: r["match_threshold"])


def _shown(path: Path) -> str:
    """A path as the results file records it: relative to the repository when inside it."""
    return str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)


def arm_summary(name: str, log: Path, tuning_file: Path, prior_steps: int = 0) -> dict[str, Any]:
    """One arm; ``steps`` and the curve's steps count ``prior_steps`` of an earlier run it continued."""
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    train = [r for r in rows if "lr" in r]
    tuning = json.loads(tuning_file.read_text())
    row = served_row(tuning)
    return {
        "arm": name, "train_log": _shown(log), "tuning_file": _shown(tuning_file),
        "model": tuning.get("model"), "tuning_command": tuning.get("command"),
        "pairs_per_split": tuning.get("pairs_per_split"), "steps": prior_steps + max(r["step"] for r in train),
        "prior_steps": prior_steps,
        "curve": [{"step": prior_steps + r["step"], "l_nce": round(r["l_nce"], 4), "l_single": round(r["l_single"], 4)}
                  for r in train],
        "validation": [{"step": prior_steps + r["step"], **r["val"]} for r in rows if "val" in r],
        "served": {s: {k: row[s][k] for k in ("ir", "nfmr", "acc_s", "acc_r", "num_correspondences")} for s in SPLITS},
    }


def plot(results: dict[str, Any], png: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for arm in results["arms"]:
        a.plot([c["step"] for c in arm["curve"]], [c["l_nce"] for c in arm["curve"]], label=arm["arm"])
    a.set_xlabel("training step")
    a.set_ylabel("descriptor cross-entropy l_nce (EMA)")
    a.legend()
    labels = [f"{s} {m}" for s in SPLITS for m in ("IR", "NFMR")]
    w = 0.8 / max(1, len(results["arms"]))
    for i, arm in enumerate(results["arms"]):
        vals = [100 * arm["served"][s][m] for s in SPLITS for m in ("ir", "nfmr")]
        b.bar([x + i * w for x in range(len(labels))], vals, w, label=arm["arm"])
    b.set_xticks([x + w * (len(results["arms"]) - 1) / 2 for x in range(len(labels))], labels, fontsize=8)
    b.set_ylabel("% (served post-processing)")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arm", nargs=4, action="append", metavar=("NAME", "TRAIN_LOG", "TUNING_JSON", "PRIOR_STEPS"),
                    help="one model (repeat); PRIOR_STEPS: steps of the run it continued (0: none); "
                         "default: the committed arms")
    ap.add_argument("--out", type=Path, default=RES / "feature_sets.json")
    args = ap.parse_args(argv)
    arms = [(n, Path(lg).resolve(), Path(t).resolve(), int(p)) for n, lg, t, p in args.arm] if args.arm else DEFAULT_ARMS
    results = {"meta": {"command": "python bench/feature_sets.py " + " ".join(sys.argv[1:] if argv is None else argv),
                        "row": "served post-processing: consistency filter + anchor refinement, threshold 0.05"},
               "arms": [arm_summary(*a) for a in arms]}
    for arm in results["arms"]:
        s = arm["served"]
        print(f"{arm['arm']:>45}: {arm['steps']} steps, 4DMatch-like IR {s['4dmatch']['ir']:.1%} NFMR "
              f"{s['4dmatch']['nfmr']:.1%}, 4DLoMatch-like IR {s['4dlomatch']['ir']:.1%} NFMR "
              f"{s['4dlomatch']['nfmr']:.1%}")
    write_results(results, args.out, plot)


if __name__ == "__main__":
    main()
