"""Choose the non-rigid correspondence defaults on TRAINING-range pairs (never the held-out benchmark seeds).

    python bench/nonrigid_tuning.py     # -> bench/results/nonrigid-tuning.json

Sweeps ``match_threshold`` without the local-consistency filter, with it, and with it plus the anchor refinement
(``flow.refine``: each anchor's target from its local rigid motion), at S = 1 on pairs from sequences 90,000..
(training seed range, past the sequences trained on) and reports IR / NFMR / AccS / AccR per setting. The
exported defaults (``--set flow....`` in ``make export-nonrigid``) are the best NFMR + IR here.

``--seeds trained`` takes the pairs from the sequences the committed model was trained on (0..599) instead: does
the model fit its own training shapes better than unseen ones (overfitting: more data would help) or not
(underfitting: a bigger or different model would)?
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import write_results  # noqa: E402
from bench.nonrigid import correspondence_metrics, test_pairs  # noqa: E402
from models.data.deforming import MATCH_SPLITS  # noqa: E402
from service.pipeline.nonrigid import NonRigidPipeline  # noqa: E402
from service.settings import DEFAULT_NONRIGID_MODEL_DIR  # noqa: E402

TUNING_SEEDS = range(90_000, 91_000)
TRAINED_SEEDS = range(0, 600)            # the committed model's training sequences (README, Non-rigid mode)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_NONRIGID_MODEL_DIR)
    ap.add_argument("--pairs-per-split", type=int, default=20)
    ap.add_argument("--thresholds", type=float, nargs="+", default=[0.0, 0.05, 0.1])
    ap.add_argument("--seeds", choices=("tuning", "trained"), default="tuning",
                    help="tuning: sequences 90,000.. (default); trained: the training sequences 0..599")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "nonrigid-tuning.json")
    args = ap.parse_args()
    pipe = NonRigidPipeline.load(args.model_dir, threads=args.threads)
    seeds = TRAINED_SEEDS if args.seeds == "trained" else TUNING_SEEDS
    pairs = {k: test_pairs(lo, hi, args.pairs_per_split, seeds) for k, (lo, hi) in MATCH_SPLITS.items()}
    rows = []
    for consistency, refine in ((False, False), (True, False), (True, True)):
        pipe.flow_cfg.update(consistency=consistency, refine=refine)
        for thr in args.thresholds:
            row: dict = {"consistency": consistency, "refine": refine, "match_threshold": thr}
            for split, ps in pairs.items():
                ms = []
                for p in ps:
                    r = pipe.register(p.src, p.ref, num_steps=1, match_threshold=thr)
                    c = r.correspondences[:, :2].astype(int)
                    ms.append(correspondence_metrics(p, c, r.flow.astype(np.float64)))
                    err = np.linalg.norm(p.src_warped[c[:, 0]] - p.ref[c[:, 1]], axis=1)
                    ms[-1]["ir_8cm"] = float(np.mean(err < 0.08)) if len(c) else 0.0   # near misses: IR at 8 cm
                row[split] = {m: round(float(np.mean([x[m] for x in ms])), 4)
                              for m in ("ir", "ir_8cm", "nfmr", "acc_s", "acc_r", "num_correspondences")}
            rows.append(row)
            print(json.dumps(row), flush=True)
    best = max(rows, key=lambda r: r["4dmatch"]["nfmr"] + r["4dlomatch"]["nfmr"] + r["4dmatch"]["ir"])
    out = {"rows": rows, "best": best, "pairs_per_split": args.pairs_per_split, "seeds": f"{seeds.start}..",
           "model": pipe.info()["model_name"] + " " + pipe.info()["version"],
           "command": "python bench/nonrigid_tuning.py " + " ".join(sys.argv[1:])}
    write_results(out, args.out)
    print("best", best)


if __name__ == "__main__":
    main()
