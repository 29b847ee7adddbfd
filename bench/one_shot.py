"""Does the denoiser beat one-shot matching of the same features? (The paper's claim, on our CPU-trained model.)

    python bench/one_shot.py          # -> bench/results/one_shot.json and .png

One-shot = the backbone's superpoint features matched in one shot, without g_θ: dual softmax of the cosine
similarities (temperature 0.02, ``service.pipeline.one_shot_plan``; GeoTransformer / Lepard's coarse matching),
then the service's own correspondence selection, RANSAC / flow, ranking and refinement. Held-out pairs:
Rigid (the pairs of bench/rigid.py: rng 2026, real pairs as given and moved 6 times, then 100 synthetic pairs
per overlap split): ``diffusion`` = the service (K = 3 DDIM chains, escalating to 8 when not ok); ``one_shot``
= the one-shot plan as the only hypothesis (no escalation: it has no seed to vary); ``pooled`` = the service
with the one-shot plan as one more hypothesis (``RegistrationPipeline.one_shot``), ranked with the chains;
``at_escalation`` = the service, the one-shot plan joining the 5 extra chains only when it escalates (so an
answer that is ``ok`` after the first 3 chains is the service's, bit for bit).
Non-rigid (the pairs of bench/nonrigid.py, 60 per split): ``diffusion`` = the service at S = 1; ``one_shot`` =
the one-shot plan with match threshold 0.01 (temperature and threshold picked on training-range pairs, seeds
90,000.., where they gave the best 4DMatch-like NFMR).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import pyplot, run_meta, write_results  # noqa: E402
from bench.nonrigid import correspondence_metrics, test_pairs  # noqa: E402
from bench.rigid import REAL, RRE_MAX, RTE_MAX, errors, real_pairs, synthetic_pairs  # noqa: E402
from models.data.deforming import MATCH_SPLITS  # noqa: E402
from service.pipeline import ONE_SHOT_TEMPERATURE, RegistrationPipeline  # noqa: E402
from service.pipeline.nonrigid import NonRigidPipeline  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR, DEFAULT_NONRIGID_MODEL_DIR  # noqa: E402

NONRIGID_ONE_SHOT_THRESHOLD = 0.01


def rigid_runs(pipe: RegistrationPipeline, p: dict[str, Any]) -> dict[str, bool]:
    out = {}
    for name, one_shot, k, esc in (("diffusion", None, 3, 8), ("one_shot", "only", 1, None), ("pooled", "pooled", 3, 8),
                                   ("at_escalation", "escalation", 3, 8)):
        pipe.one_shot = one_shot       # "only": no DDIM chain, and no escalation (the plan has no seed to vary)
        r = pipe.register(p["src"], p["ref"], seed=0, num_hypotheses=k, escalate_to=esc)
        rre, rte = errors(r.transformation, p["gt"])
        out[name] = bool(rre < RRE_MAX and rte < RTE_MAX)
    pipe.one_shot = None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs-per-split", type=int, default=100)
    ap.add_argument("--nonrigid-pairs-per-split", type=int, default=60)
    ap.add_argument("--real-motions", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "one_shot.json")
    args = ap.parse_args()
    from tqdm import tqdm
    pipe = RegistrationPipeline.load(DEFAULT_MODEL_DIR, threads=args.threads)
    rng = np.random.default_rng(2026)               # bench/rigid.py's draw order, so the same pairs
    splits: dict[str, list[dict[str, Any]]] = {}
    if (REAL / "pairs.json").exists():
        splits["real_3dmatch"] = real_pairs(rng, motions=0)
        splits["real_3dmatch_moved"] = real_pairs(rng, motions=args.real_motions)
    splits["synthetic_overlap_10_30"] = synthetic_pairs(args.pairs_per_split, 0.1, 0.3, rng)
    splits["synthetic_overlap_30_100"] = synthetic_pairs(args.pairs_per_split, 0.3, 1.01, rng)
    results: dict[str, Any] = {"rigid": {}, "nonrigid": {}}
    for split, pairs in splits.items():
        rows = [rigid_runs(pipe, p) for p in tqdm(pairs, desc=split, unit="pair")]
        results["rigid"][split] = {"pairs": len(rows), **{m: float(np.mean([r[m] for r in rows])) for m in rows[0]},
                                   "one_shot_only_right": int(sum(r["one_shot"] and not r["diffusion"] for r in rows)),
                                   "diffusion_only_right": int(sum(r["diffusion"] and not r["one_shot"] for r in rows))}
        print(split, results["rigid"][split], flush=True)
    nr = NonRigidPipeline.load(DEFAULT_NONRIGID_MODEL_DIR, threads=args.threads)
    for split, (lo, hi) in MATCH_SPLITS.items():
        per: dict[str, list[dict[str, float]]] = {"diffusion": [], "one_shot": []}
        for p in tqdm(test_pairs(lo, hi, args.nonrigid_pairs_per_split), desc=split, unit="pair"):
            for m in per:
                nr.one_shot = m == "one_shot"
                r = nr.register(p.src, p.ref, num_steps=1,
                                match_threshold=NONRIGID_ONE_SHOT_THRESHOLD if nr.one_shot else None)
                per[m].append(correspondence_metrics(p, r.correspondences[:, :2].astype(int), r.flow.astype(np.float64)))
        nr.one_shot = False
        results["nonrigid"][split] = {m: {k: float(np.mean([x[k] for x in rows])) for k in ("ir", "nfmr", "epe")}
                                      for m, rows in per.items()}
        results["nonrigid"][split]["pairs"] = len(per["diffusion"])
        print(split, results["nonrigid"][split], flush=True)
    results["meta"] = run_meta(pipe.manifest, nonrigid_model=f"{nr.manifest.model_name} {nr.manifest.version}",
                               temperature=ONE_SHOT_TEMPERATURE, nonrigid_one_shot_threshold=NONRIGID_ONE_SHOT_THRESHOLD,
                               ort_threads=args.threads,
                               criteria=f"rigid: RRE < {RRE_MAX} deg and RTE < {RTE_MAX} m; non-rigid: bench/nonrigid.py's")
    write_results(results, args.out, plot)


def plot(results: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    rs = results["rigid"]
    names = list(rs)
    for i, m in enumerate(("diffusion", "one_shot", "pooled", "at_escalation")):
        axes[0].bar(np.arange(len(names)) + (i - 1.5) * 0.2, [rs[s][m] for s in names], 0.2, label=m)
    axes[0].set_xticks(range(len(names)), [n.replace("synthetic_", "").replace("real_3dmatch", "real") for n in names],
                       fontsize=8)
    axes[0].set_ylabel("registration recall")
    axes[0].set_title("rigid")
    axes[0].legend(fontsize=8)
    nr = results["nonrigid"]
    splits = list(nr)
    for i, m in enumerate(("diffusion", "one_shot")):
        axes[1].bar(np.arange(len(splits) * 2) + (i - 0.5) * 0.4,
                    [nr[s][m][k] for s in splits for k in ("ir", "nfmr")], 0.4, label=m)
    axes[1].set_xticks(range(len(splits) * 2), [f"{s} {k.upper()}" for s in splits for k in ("ir", "nfmr")], fontsize=8)
    axes[1].set_title("non-rigid")
    axes[1].legend(fontsize=8)
    fig.suptitle("denoiser vs one-shot matching of the same backbone features (held-out pairs)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
