"""Model selection: registration recall of candidate rigid models at several DDIM step counts, on TRAINING-range
pairs (never the held-out test scenes, so choosing a model here does not tune it to the benchmark).

    python bench/compare_models.py --model-dir artifacts/diffreg-pc2pc-0.2.0 --model-dir runs/candidate \\
        --steps 1 20                      # -> bench/results/compare_models.json

Pairs: scenes 60,000.. (10-30 % overlap) and 61,000.. (> 30 %) of models.data.synthetic.TRAIN_SEEDS, past the
400 scenes the committed model was trained on and the 50,000.. scenes the trust calibration uses; each source
in a random frame (the bench/rigid.py motion). Success = RRE < 15 deg and RTE < 0.3 m; the service defaults
otherwise (K = 3 chains, seed 0).

``--trained-scenes`` adds the same two splits drawn from scenes the committed model WAS trained on (0.. and 200..
of its 400): recall much higher there than on the unseen training-range scenes would mean it overfits its scenes
(more scene variety would help); about the same, that it underfits (a bigger or different model would).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Iterable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import machine, write_results  # noqa: E402
from bench.rigid import RRE_MAX, RTE_MAX, errors, synthetic_pairs  # noqa: E402
from models.data.synthetic import TRAIN_SEEDS  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402

SPLITS = {"train_range_overlap_10_30": (0.1, 0.3, 60_000), "train_range_overlap_30_100": (0.3, 1.01, 61_000)}
TRAINED_SPLITS = {"trained_scenes_overlap_10_30": (0.1, 0.3, 0), "trained_scenes_overlap_30_100": (0.3, 1.01, 200)}


def train_range_pairs(count: int, lo: float, hi: float, first: int, rng: np.random.Generator) -> list[dict[str, Any]]:
    """bench/rigid.py's pairs, from training-range scenes ``first``.. instead of the held-out ones."""
    return synthetic_pairs(count, lo, hi, rng, seeds=range(first, TRAIN_SEEDS.stop))


def recall(pipe: RegistrationPipeline, pairs: Iterable[dict[str, Any]], num_steps: int) -> float:
    """Share of ``pairs`` registered (bench/rigid.py's criterion) with the service defaults and ``num_steps``."""
    ok = []
    for p in pairs:
        rre, rte = errors(pipe.register(p["src"], p["ref"], seed=0, num_steps=num_steps).transformation, p["gt"])
        ok.append(rre < RRE_MAX and rte < RTE_MAX)
    return float(np.mean(ok))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, action="append", required=True, help="repeat for each candidate")
    ap.add_argument("--steps", type=int, nargs="+", default=[1, 20])
    ap.add_argument("--pairs-per-split", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--trained-scenes", action="store_true", help="also pairs of the committed model's own training "
                    "scenes (0..399), to tell overfitting from underfitting")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "compare_models.json")
    args = ap.parse_args()
    from tqdm import tqdm
    rng = np.random.default_rng(11)
    splits = {k: train_range_pairs(args.pairs_per_split, lo, hi, first, rng) for k, (lo, hi, first) in SPLITS.items()}
    all_splits = dict(SPLITS)
    if args.trained_scenes:                      # drawn after the others, so those stay the same pairs
        all_splits |= TRAINED_SPLITS
        splits |= {k: train_range_pairs(args.pairs_per_split, lo, hi, first, rng)
                   for k, (lo, hi, first) in TRAINED_SPLITS.items()}
    models = []
    for d in args.model_dir:
        pipe = RegistrationPipeline.load(d, threads=args.threads)
        entry: dict[str, Any] = {"model_dir": str(d), "model": pipe.manifest.data["model_name"],
                                 "version": pipe.manifest.version, "graph_sha256": pipe.manifest.data.get("graphs"),
                                 "recall": {}}
        for s in args.steps:
            for name, pairs in splits.items():
                t0 = time.time()
                rec = recall(pipe, tqdm(pairs, desc=f"{d.name} S={s} {name}", unit="pair"), s)
                entry["recall"][f"S{s}_{name}"] = rec
                print(f"{d}: S={s} {name}: recall {rec:.3f} ({time.time() - t0:.0f} s)", flush=True)
        models.append(entry)
    res = {"models": models, "meta": {"pairs_per_split": args.pairs_per_split, "steps": args.steps,
                                      "splits": {k: {"overlap": [lo, hi], "first_scene_seed": f}
                                                 for k, (lo, hi, f) in all_splits.items()},
                                      "machine": machine(),
                                      "command": "python bench/compare_models.py " + " ".join(sys.argv[1:])}}
    write_results(res, args.out)


if __name__ == "__main__":
    main()
