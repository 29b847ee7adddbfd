"""Ranking and escalation of the K DDIM hypotheses, measured on development pairs.

    python bench/escalation.py --threads 1     # -> bench/results/escalation.json

Three settings on the same pairs: ``fitness_k3`` (3 chains ranked by fitness, the earlier pipeline),
``confidence_k3`` (3 chains, distinct poses ranked by their calibrated confidence) and ``escalate_k8`` (the
service default: as confidence_k3, plus 5 more chains when the answer is not ok). Pairs: training-range scenes
past those the committed model and the trust calibration used (as bench/compare_models.py: 60,000.. at 10-30 %
overlap, 61,000.. above 30 %), and non-overlapping pairs of two different rooms from scenes 70,000.. (as
models.data.trust_pairs builds them). None are the held-out benchmark scenes, so the choice made here is not
tuned to bench/rigid.py or bench/trust.py. Per setting: recall (RRE < 15 deg, RTE < 0.3 m), the share marked
failed / ok, the share escalated, median time per pair.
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
from bench.compare_models import train_range_pairs  # noqa: E402
from bench.rigid import RRE_MAX, RTE_MAX, errors  # noqa: E402
from models.data.trust_pairs import trust_pairs  # noqa: E402
from service.pipeline import DEFAULT_HYPOTHESES, ESCALATE_HYPOTHESES, RegistrationPipeline  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402

SETTINGS = {"fitness_k3": (False, None), "confidence_k3": (True, None), "escalate_k8": (True, ESCALATE_HYPOTHESES)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR)
    ap.add_argument("--pairs", type=int, default=100, help="per overlap split")
    ap.add_argument("--non-overlapping", type=int, default=80)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "escalation.json")
    args = ap.parse_args()
    pipe = RegistrationPipeline.load(args.model_dir, threads=args.threads)
    rng = np.random.default_rng(11)
    splits = {"dev_overlap_10_30": train_range_pairs(args.pairs, 0.1, 0.3, 60_000, rng),
              "dev_overlap_30_100": train_range_pairs(args.pairs, 0.3, 1.01, 61_000, rng),
              "dev_non_overlapping": [p for p in trust_pairs(range(70_000, 100_000), 2 * args.non_overlapping, 0.5,
                                                             np.random.default_rng(5)) if not p["overlapping"]]
              [:args.non_overlapping]}
    summary: dict[str, Any] = {}
    per_pair: dict[str, list[dict[str, Any]]] = {}
    for split, pairs in splits.items():
        summary[split] = {}
        per_pair[split] = [{"name": p["name"], "overlap": round(float(p["overlap"]), 4)} for p in pairs]
        for name, (by_conf, esc) in SETTINGS.items():
            pipe.confidence_ranking = by_conf
            ok, status, times, k = [], [], [], []
            for i, p in enumerate(pairs):
                t0 = time.perf_counter()
                r = pipe.register(p["src"], p["ref"], num_hypotheses=DEFAULT_HYPOTHESES, escalate_to=esc)
                times.append(time.perf_counter() - t0)
                status.append(r.status)
                k.append(len(r.hypotheses))
                good = None
                if p["gt"] is not None:
                    rre, rte = errors(r.transformation, p["gt"])
                    good = bool(rre < RRE_MAX and rte < RTE_MAX)
                    ok.append(good)
                per_pair[split][i][name] = {"correct": good, "status": r.status, "hypotheses": k[-1],
                                            "confidence": round(float(r.confidence or 0.0), 4),
                                            "time_s": round(times[-1], 3)}
            summary[split][name] = {"pairs": len(pairs), "recall": float(np.mean(ok)) if ok else None,
                                    "failed_share": float(np.mean([s == "failed" for s in status])),
                                    "ok_share": float(np.mean([s == "ok" for s in status])),
                                    "escalated_share": float(np.mean([n > DEFAULT_HYPOTHESES for n in k])),
                                    "median_time_s": float(np.median(times))}
            print(split, name, summary[split][name], flush=True)
    pipe.confidence_ranking = True
    meta = run_meta(pipe.manifest, ort_threads=args.threads, criteria=f"RRE < {RRE_MAX} deg and RTE < {RTE_MAX} m")
    write_results({"summary": summary, "per_pair": per_pair, "meta": meta}, args.out)


if __name__ == "__main__":
    main()
