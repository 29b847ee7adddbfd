"""Fit the confidence calibration of an exported model on TRAINING-range synthetic pairs.

    python export/calibrate.py --model-dir artifacts/diffreg-pc2pc-0.2.0          # -> <model-dir>/calibration.json

Runs the service pipeline (NumPy + onnxruntime, exactly what a request runs, default hypotheses) on pairs
from scenes of the training seed range (models.data.synthetic.TRAIN_SEEDS, starting at --first-seed, past
the scenes the network was trained on; never the held-out TEST_SEEDS), 20 % of them from two different
scenes, labels each answer correct (RRE < 15 deg, RTE < 0.3 m) or not, and fits
service.pipeline.trust.Calibration. bench/trust.py measures the result on held-out pairs.

The service's answers depend on the calibration itself (hypotheses are ranked by calibrated confidence, and an
answer that is not "ok" escalates to more chains), so a fit on answers collected without one describes a
different pipeline. ``--collect-with <calibration.json>`` collects the answers as the service gives them with
that calibration loaded (ranking + escalation) and refits on those: one fixed-point step from the previous fit.

    python export/calibrate.py --model-dir artifacts/diffreg-pc2pc-0.2.0 --threads 1 \
        --collect-with artifacts/diffreg-pc2pc-0.2.0/calibration.json

``--max-failed-correct`` is the share of the correct calibration answers (out of fold) that the ``failed``
threshold may mark failed; it trades that share against the share of non-overlapping pairs marked failed (our
targets: <= 5 % and >= 90 %). The default 0.035 balances the two margins on the out-of-fold answers of the
pipeline with escalation (3.5 % vs 92 %; 3 %, the earlier default, gave 2.9 % vs 89 % there); the script
prints that trade-off for a few budgets. ``--rows-out`` saves the collected answers and ``--from-rows`` refits
from them without running the pipeline again (same fit, other settings).

``--second-look swap`` collects the answers of a pipeline with the second look, with ``--collect-with``'s
calibration deciding (ranking, escalation, whether to look again, which answer to keep), and writes
<model-dir>/calibration-second-look.json: the service reports those answers' confidence and status from it and
leaves calibration.json (which must be the one collected with) to decide. The two files go together.

    python export/calibrate.py --model-dir artifacts/diffreg-pc2pc-0.2.0 --threads 1 --second-look swap \
        --collect-with artifacts/diffreg-pc2pc-0.2.0/calibration.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.data.synthetic import TRAIN_SEEDS  # noqa: E402
from models.data.trust_pairs import is_correct, pass_looks, record_passes, trust_pairs  # noqa: E402
from service.pipeline import SECOND_LOOK_CALIBRATION, RegistrationPipeline  # noqa: E402
from service.pipeline.manifest import ModelManifest  # noqa: E402
from service.pipeline.pose import icp_method  # noqa: E402
from service.settings import ONE_SHOT_SETTINGS, SECOND_LOOK_SETTINGS, served_switches  # noqa: E402
from service.pipeline.trust import (Calibration, auroc, choose_thresholds, feature_matrix,  # noqa: E402
                                    out_of_fold_confidence, reliability)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, required=True)
    ap.add_argument("--pairs", type=int, default=1800)
    ap.add_argument("--non-overlap", type=float, default=0.2)
    ap.add_argument("--first-seed", type=int, default=50_000, help="first training-range scene seed used")
    ap.add_argument("--threads", type=int, default=2)
    served = served_switches()
    ap.add_argument("--one-shot", choices=ONE_SHOT_SETTINGS, default=served["one_shot"],
                    help="collect the answers of a pipeline with the one-shot hypothesis (serve it with the same "
                         f"DIFFREG_ONE_SHOT); default {served['one_shot']}, as served")
    ap.add_argument("--second-look", choices=SECOND_LOOK_SETTINGS, default=served["second_look"],
                    help="collect the answers of a pipeline with the second look (DIFFREG_SECOND_LOOK); it decides "
                         f"by a calibration's confidence, so it needs --collect-with; default {served['second_look']}, "
                         "as served")
    ap.add_argument("--l2", type=float, default=1e-2, help="L2 penalty of the logistic regression")
    ap.add_argument("--folds", type=int, default=5, help="folds (by scene) for Platt scaling and the thresholds")
    ap.add_argument("--collect-with", type=Path, default=None,
                    help="calibration.json loaded while collecting the answers (the service's confidence ranking and "
                         "escalation); default: none (fitness ranking, no escalation)")
    ap.add_argument("--max-failed-correct", type=float, default=0.035,
                    help="share of correct calibration answers the failed threshold may mark failed (see above)")
    ap.add_argument("--rows-out", type=Path, default=None,
                    help="also write every pair's name, label and trust features here (JSON), for feature studies "
                         "without re-running the pipeline")
    ap.add_argument("--from-rows", type=Path, nargs="+", default=None,
                    help="refit from answers saved by --rows-out instead of running the pipeline (several files: "
                         "their rows together, e.g. two collections from different training scenes)")
    args = ap.parse_args()
    if args.from_rows is not None:
        items, meta = load_rows(args.from_rows)
        meta["refit_from_rows"] = "python export/calibrate.py " + " ".join(sys.argv[1:])
    else:
        items, meta = collect(args)
    if args.rows_out is not None:
        args.rows_out.parent.mkdir(parents=True, exist_ok=True)
        args.rows_out.write_text(json.dumps({"meta": meta, "rows": items}))
    fit(args, items, meta)


def scene_group(name: str) -> str:
    """A calibration pair's cross-validation group: its scene; a non-overlapping pair ("a-vs-b") goes with
    its first scene."""
    return name.split("-vs-")[0]


def load_rows(paths: list[Path]) -> tuple[list[dict], dict]:
    """Rows saved by --rows-out -> (all rows, meta). One file keeps its meta; several are listed under
    ``collections`` with the counts summed and the pipeline they describe (one-shot mode, second look, the
    calibration collected with), which must be the same in all. A scene in two files would put one room on both
    sides of a cross-validation split, so that is refused."""
    saved = [json.loads(p.read_text()) for p in paths]
    if len(saved) == 1:
        return saved[0]["rows"], dict(saved[0]["meta"])
    seen: set[str] = set()
    for s, path in zip(saved, paths):
        scenes = {part for it in s["rows"] for part in it["name"].split("-vs-")}
        if scenes & seen:
            raise SystemExit(f"{path}: scenes also in an earlier --from-rows file: {sorted(scenes & seen)[:5]}")
        seen |= scenes
    meta: dict = {k: sum(int(s["meta"][k]) for s in saved) for k in ("pairs", "non_overlapping", "correct")}
    for k in ("one_shot", "second_look", "collected_with"):    # what pipeline answered: one for all files
        values = [s["meta"].get(k) for s in saved]
        if any(v != values[0] for v in values):
            raise SystemExit(f"--from-rows files collected with different {k}: {values}")
        meta[k] = values[0]
    return [it for s in saved for it in s["rows"]], {**meta, "collections": [s["meta"] for s in saved]}


def collect(args: argparse.Namespace) -> tuple[list[dict], dict]:
    """Run the service pipeline on the calibration pairs -> (rows: name, overlap, label, features; meta)."""
    from tqdm import tqdm
    assert args.first_seed in TRAIN_SEEDS
    # fit from the raw features; a calibration only steers which answer is given (--collect-with)
    collect_cal = Calibration.load(args.collect_with) if args.collect_with is not None else None
    pipe = RegistrationPipeline(ModelManifest.load(args.model_dir), args.threads, collect_cal)
    pipe.one_shot = args.one_shot
    pipe.second_look = args.second_look
    if pipe.second_look and collect_cal is None:
        raise SystemExit("--second-look swap needs --collect-with (the second look compares calibrated confidences)")
    rng = np.random.default_rng(7)
    pairs = trust_pairs(range(args.first_seed, TRAIN_SEEDS.stop), args.pairs, args.non_overlap, rng)
    rows, labels, looks = [], [], []
    passes = record_passes(pipe)
    t0 = time.time()
    for p in tqdm(pairs, desc="calibration pairs", unit="pair"):
        passes.clear()
        r = pipe.register(p["src"], p["ref"], seed=0)
        rows.append(r.trust_features)
        labels.append(is_correct(r.transformation, p["gt"]))
        looks.append(pass_looks(passes, p["gt"]) if pipe.second_look else None)
    meta = {"pairs": len(pairs), "non_overlapping": int(sum(not p["overlapping"] for p in pairs)),
            "correct": int(sum(labels)), "first_scene_seed": args.first_seed,
            "seed_range": "training (models.data.synthetic.TRAIN_SEEDS)", "model_version": pipe.manifest.version,
            "icp_method": icp_method(pipe.config["pose"]),
            "one_shot": args.one_shot, "second_look": args.second_look,
            "collected_with": None if collect_cal is None else {
                "thresholds": collect_cal.thresholds, "fit_on": collect_cal.meta.get("command")},
            "command": "python export/calibrate.py " + " ".join(sys.argv[1:]), "fit_seconds": round(time.time() - t0)}
    return [{"name": p["name"], "overlapping": p["overlapping"], "overlap": p["overlap"], "correct": bool(c),
             "features": r, **({"looks": lk} if lk is not None else {})}
            for p, c, r, lk in zip(pairs, labels, rows, looks)], meta


def fit(args: argparse.Namespace, items: list[dict], meta: dict) -> None:
    """Fit, report the failed-threshold trade-off, write <model-dir>/calibration.json (output_name)."""
    rows, labels = [it["features"] for it in items], [bool(it["correct"]) for it in items]
    groups = [scene_group(it["name"]) for it in items]
    cal = Calibration.fit(rows, labels, {**meta, "max_failed_correct": args.max_failed_correct}, groups=groups,
                          folds=args.folds, l2=args.l2, max_failed_correct=args.max_failed_correct)
    conf = [cal.confidence(r) for r in rows]
    ece, _ = reliability(conf, labels)
    cal.meta["in_sample"] = {"auroc": auroc(conf, labels), "ece": ece}
    y = np.asarray(labels, dtype=bool)
    # the same out-of-fold confidences Calibration.fit read its thresholds from, for the other budgets
    oof, _ = out_of_fold_confidence(feature_matrix(rows), y.astype(np.float64), groups, args.folds, args.l2)
    none = np.array([not it["overlapping"] for it in items])
    trade = {}
    for budget in sorted({0.02, 0.03, 0.035, 0.04, 0.05, args.max_failed_correct}):
        t = choose_thresholds(oof, y, budget)["failed"]
        trade[str(budget)] = {"failed_threshold": t, "correct_failed": round(float(np.mean(oof[y] < t)), 4),
                              "non_overlapping_failed": round(float(np.mean(oof[none] < t)), 4) if none.any() else None}
    cal.meta["failed_threshold_tradeoff_out_of_fold"] = trade
    out = args.model_dir / output_name(meta)
    cal.save(out)
    print(json.dumps({"thresholds": cal.thresholds, **cal.meta}, indent=1))
    print(f"wrote {out}")


def output_name(meta: dict) -> str:
    """calibration.json, or SECOND_LOOK_CALIBRATION for answers collected with a second look: those only report
    the second-look pipeline's answers, while the calibration.json they were collected with still decides."""
    return "calibration.json" if (meta.get("second_look") or "none") == "none" else SECOND_LOOK_CALIBRATION


if __name__ == "__main__":
    main()
