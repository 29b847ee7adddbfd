"""Is the non-rigid matcher the limit? Its post-processing fed the training labels, and the model on its own shapes.

    python bench/nonrigid_ceiling.py     # -> bench/results/nonrigid_ceiling.json and .png

Three rows per split (4DMatch-like, 4DLoMatch-like), the 4DMatch metrics of bench/nonrigid.py at S = 1:

* ``labels``: the served pipeline (consistency filter, anchor refinement, flow interpolation, at the model's
  threshold) with the matching matrix replaced by the **ground-truth superpoint matches**: mutual nearest
  superpoints within the training match radius after the true deformation, exactly what training labels as a
  match (each source superpoint moved by its nearest source point's true motion). The ceiling of everything after
  the matcher; the pairs are the tuning ones (sequences 90,000.., never trained on).
* ``model_unseen``: the model on the same pairs.
* ``model_trained``: the model on pairs of the first ``--trained-sequences`` sequences it was trained on
  (0..; the committed model saw 0..599): if it matched its own training shapes much better than unseen ones it
  would overfit (more data would help); if not, it underfits (a model that can fit them would help).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import pyplot, run_meta, write_results  # noqa: E402
from bench.nonrigid import correspondence_metrics, test_pairs  # noqa: E402
from bench.nonrigid_tuning import TUNING_SEEDS  # noqa: E402
from models.data.deforming import MATCH_SPLITS, DeformPair  # noqa: E402
from service.pipeline.nonrigid import NonRigidPipeline  # noqa: E402
from service.settings import DEFAULT_NONRIGID_MODEL_DIR  # noqa: E402

METRICS = ("ir", "nfmr", "acc_s", "acc_r", "num_correspondences")


def label_plan(pair: DeformPair, radius: float) -> Callable[..., tuple[np.ndarray, int]]:
    """A NonRigidPipeline.plan that returns the ground-truth superpoint matches of ``pair`` as the plan."""
    def plan(src: Any, ref: Any, *_: Any) -> tuple[np.ndarray, int]:
        sp_s = src.points_c.astype(np.float64) + pair.src.mean(0)        # the pipeline re-centres each cloud
        sp_r = ref.points_c.astype(np.float64) + pair.ref.mean(0)
        nn = cKDTree(pair.src).query(sp_s)[1]
        moved = pair.src_warped[nn] + (sp_s - pair.src[nn])
        d, j = cKDTree(sp_r).query(moved)
        back = cKDTree(moved).query(sp_r)[1]
        x0 = np.zeros((len(sp_s), len(sp_r)), np.float32)
        a = np.nonzero((d < radius) & (back[j] == np.arange(len(sp_s))))[0]
        x0[a, j[a]] = 1.0
        return x0, 0
    return plan


def run(pipe: NonRigidPipeline, pairs: list[DeformPair], labels: bool) -> dict[str, float]:
    served_plan, ms = pipe.plan, []
    radius = float(pipe.config["preprocess"]["match_radius"])
    try:
        for p in pairs:
            if labels:
                pipe.plan = label_plan(p, radius)  # type: ignore[method-assign]
            r = pipe.register(p.src, p.ref, num_steps=1)
            ms.append(correspondence_metrics(p, r.correspondences[:, :2].astype(int), r.flow.astype(np.float64)))
    finally:
        pipe.plan = served_plan  # type: ignore[method-assign]
    return {m: round(float(np.mean([x[m] for x in ms])), 4) for m in METRICS} | {"pairs": len(pairs)}


def plot(results: dict[str, Any], path: Path) -> None:
    """IR and NFMR of each row, per split, as grouped bars."""
    plt = pyplot()
    if plt is None:
        return
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
    for ax, metric in zip(axes, ("ir", "nfmr")):
        splits = list(results["splits"])
        rows = list(results["splits"][splits[0]])
        w = 0.8 / len(rows)
        for k, row in enumerate(rows):
            ax.bar(np.arange(len(splits)) + k * w, [results["splits"][s][row][metric] * 100 for s in splits], w,
                   label=row)
        ax.set_xticks(np.arange(len(splits)) + w * (len(rows) - 1) / 2, splits)
        ax.set_title(metric.upper(), fontsize=10)
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("%")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"non-rigid: ground-truth superpoint matches vs {results['meta']['model']} "
                 f"{results['meta']['version']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_NONRIGID_MODEL_DIR)
    ap.add_argument("--pairs-per-split", type=int, default=30)
    ap.add_argument("--trained-sequences", type=int, default=600, help="the model's training sequences 0..N-1")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "nonrigid_ceiling.json")
    args = ap.parse_args()
    pipe = NonRigidPipeline.load(args.model_dir, threads=args.threads)
    out: dict[str, Any] = {"splits": {}}
    for split, (lo, hi) in MATCH_SPLITS.items():
        unseen = test_pairs(lo, hi, args.pairs_per_split, TUNING_SEEDS)
        trained = test_pairs(lo, hi, args.pairs_per_split, range(0, args.trained_sequences))
        out["splits"][split] = {"labels": run(pipe, unseen, True), "model_unseen": run(pipe, unseen, False),
                                "model_trained": run(pipe, trained, False)}
        print(split, out["splits"][split], flush=True)
    out["meta"] = run_meta(pipe.manifest, trained_sequences=args.trained_sequences, num_steps=1,
                           match_radius_m=float(pipe.config["preprocess"]["match_radius"]))
    write_results(out, args.out, plot)


if __name__ == "__main__":
    main()
