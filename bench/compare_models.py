"""Model selection: registration recall of candidate rigid models at several DDIM step counts, on TRAINING-range
pairs (never the held-out test scenes, so choosing a model here does not tune it to the benchmark).

    python bench/compare_models.py --model-dir artifacts/diffreg-pc2pc-0.2.0 --model-dir runs/candidate \\
        --steps 1 20                      # -> bench/results/compare_models.json

Pairs: scenes 60,000.. (10-30 % overlap) and 61,000.. (> 30 %) of models.data.synthetic.TRAIN_SEEDS, past the
400 scenes the committed model was trained on and the 50,000.. scenes the trust calibration uses; each source
in a random frame (the bench/rigid.py motion). Success = RRE < 15 deg and RTE < 0.3 m; the service defaults
otherwise (K = 3 chains, seed 0).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import machine  # noqa: E402
from models.data.synthetic import TRAIN_SEEDS, make_scene_fragments, sample_pairs  # noqa: E402
from models.data.trust_pairs import random_motion  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402
from service.pipeline.pose import apply_transform, rotation_error_deg  # noqa: E402

SPLITS = {"train_range_overlap_10_30": (0.1, 0.3, 60_000), "train_range_overlap_30_100": (0.3, 1.01, 61_000)}


def train_range_pairs(count: int, lo: float, hi: float, first: int, rng: np.random.Generator) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for seed in range(first, TRAIN_SEEDS.stop):
        if len(out) >= count:
            break
        frags = make_scene_fragments(seed)
        for p in sample_pairs(frags, np.random.default_rng(seed), 3, min_overlap=lo, max_overlap=hi, scene_seed=seed):
            if len(out) >= count:
                break
            m = random_motion(rng)
            out.append({"src": apply_transform(m, p.src.astype(np.float64)), "ref": p.ref.astype(np.float64),
                        "gt": p.T_src_to_ref @ np.linalg.inv(m)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, action="append", required=True, help="repeat for each candidate")
    ap.add_argument("--steps", type=int, nargs="+", default=[1, 20])
    ap.add_argument("--pairs-per-split", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "compare_models.json")
    args = ap.parse_args()
    from tqdm import tqdm
    rng = np.random.default_rng(11)
    splits = {k: train_range_pairs(args.pairs_per_split, lo, hi, first, rng) for k, (lo, hi, first) in SPLITS.items()}
    models = []
    for d in args.model_dir:
        pipe = RegistrationPipeline.load(d, threads=args.threads)
        entry: dict[str, Any] = {"model_dir": str(d), "model": pipe.manifest.data["model_name"],
                                 "version": pipe.manifest.version, "graph_sha256": pipe.manifest.data.get("graphs"),
                                 "recall": {}}
        for s in args.steps:
            for name, pairs in splits.items():
                t0, ok = time.time(), []
                for p in tqdm(pairs, desc=f"{d.name} S={s} {name}", unit="pair"):
                    r = pipe.register(p["src"], p["ref"], seed=0, num_steps=s)
                    ok.append(rotation_error_deg(r.transformation[:3, :3], p["gt"][:3, :3]) < 15.0
                              and float(np.linalg.norm(r.transformation[:3, 3] - p["gt"][:3, 3])) < 0.3)
                entry["recall"][f"S{s}_{name}"] = float(np.mean(ok))
                print(f"{d}: S={s} {name}: recall {np.mean(ok):.3f} ({time.time() - t0:.0f} s)", flush=True)
        models.append(entry)
    res = {"models": models, "meta": {"pairs_per_split": args.pairs_per_split, "steps": args.steps,
                                      "splits": {k: {"overlap": [lo, hi], "first_scene_seed": f}
                                                 for k, (lo, hi, f) in SPLITS.items()},
                                      "machine": machine(),
                                      "command": "python bench/compare_models.py " + " ".join(sys.argv[1:])}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
