"""Steps ablation: registration recall and time vs the number of DDIM steps S (and hypotheses K).

    python bench/steps.py                       # -> bench/results/steps.json, bench/results/steps.png
    python bench/steps.py --pairs-per-split 20 --steps 1 2 5 10 20 --hypotheses 1 3

Same pairs as bench/rigid.py (held-out synthetic splits by overlap; the real 3DMatch pairs moved by random
motions), same success criterion (RRE < 15 deg and RTE < 0.3 m). Time is the in-process pipeline time.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import machine, write_results  # noqa: E402
sys.path.insert(0, str(ROOT / "bench"))

from rigid import REAL, errors, real_pairs, run_diffreg, summarise, synthetic_pairs  # noqa: E402

from service.pipeline import RegistrationPipeline  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR, help="default: the service's")
    ap.add_argument("--pairs-per-split", type=int, default=40)
    ap.add_argument("--real-motions", type=int, default=4)
    ap.add_argument("--steps", type=int, nargs="*", default=[1, 2, 5, 10, 20])
    ap.add_argument("--hypotheses", type=int, nargs="*", default=[1, 3])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "steps.json")
    args = ap.parse_args()
    pipe = RegistrationPipeline.load(args.model_dir, threads=args.threads)
    rng = np.random.default_rng(2026)
    splits: dict[str, list[dict[str, Any]]] = {}
    if (REAL / "pairs.json").exists():
        splits["real_3dmatch_moved"] = real_pairs(rng, motions=args.real_motions)
    splits["synthetic_overlap_10_30"] = synthetic_pairs(args.pairs_per_split, 0.1, 0.3, rng)
    splits["synthetic_overlap_30_100"] = synthetic_pairs(args.pairs_per_split, 0.3, 1.01, rng)
    pipe.register(splits["synthetic_overlap_30_100"][0]["src"], splits["synthetic_overlap_30_100"][0]["ref"])  # warm-up
    table: dict[str, Any] = {}
    for k in args.hypotheses:
        for s in args.steps:
            key = f"K{k}_S{s}"
            fn = run_diffreg(pipe, s, k)
            table[key] = {"num_hypotheses": k, "num_steps": s, "splits": {}}
            for split, pairs in splits.items():
                rows = []
                for p in pairs:
                    out = fn(p)
                    rre, rte = errors(out["T"], p["gt"])
                    rows.append({"rre": rre, "rte": rte, "ir": out["ir"], "time_s": out["time_s"]})
                table[key]["splits"][split] = summarise(rows)
            print(key, {sp: f"{v['recall']:.2f} / {v['median_time_s']:.2f}s" for sp, v in table[key]["splits"].items()},
                  flush=True)
    info = pipe.info()
    res = {"results": table, "meta": {"model": info["model_name"], "version": info["version"],
                                      "pairs": {k: len(v) for k, v in splits.items()},
                                      "machine": machine(),
                                      "ort_threads": args.threads,
                                      "command": "python bench/steps.py " + " ".join(sys.argv[1:])}}
    write_results(res, args.out, plot)


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    table = res["results"]
    splits = list(next(iter(table.values()))["splits"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for k in sorted({v["num_hypotheses"] for v in table.values()}):
        rows = sorted((v for v in table.values() if v["num_hypotheses"] == k), key=lambda v: v["num_steps"])
        s = [v["num_steps"] for v in rows]
        for split in splits:
            axes[0].plot(s, [v["splits"][split]["recall"] * 100 for v in rows], "o-", label=f"{split}, K={k}")
        t = [np.mean([v["splits"][sp]["median_time_s"] for sp in splits]) for v in rows]
        axes[1].plot(s, t, "o-", label=f"K={k}")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("DDIM steps S")
        ax.set_xticks([1, 2, 5, 10, 20], ["1", "2", "5", "10", "20"])
    axes[0].set_ylabel("registration recall (%)")
    axes[0].legend(fontsize=6)
    axes[1].set_ylabel("median time per pair (s)")
    axes[1].legend(fontsize=7)
    fig.suptitle("DDIM steps ablation")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
