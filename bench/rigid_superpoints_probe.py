"""Probe: the same rigid model served with more (or finer) superpoints, and a second look at another grid.

    python bench/rigid_superpoints_probe.py              # training-range pairs -> rigid_superpoints_probe.json
    python bench/rigid_superpoints_probe.py --held-out   # bench/rigid.py's pairs -> rigid_superpoints_probe-heldout.json

The preprocessing caps each cloud at ``max_superpoints`` (512) by farthest point sampling on the 0.125 m grid,
and the fragments of the 10-30 % overlap split have more occupied voxels than that: the cap thins the
superpoints of the small overlapping part. The backbone and the denoiser take any number of superpoints
(their graphs have dynamic axes), so the model trained at 512 can be run at 768 or 1024, or on a 0.1 m grid:
other superpoints, other features, another answer. Each variant ``coarse_voxel:max_superpoints`` runs the
served pipeline (K = 3 chains, escalation, calibrated ranking) on the same pairs. Reported per split: recall
of each variant, and for every pair of variants (A, B) "A then B": B's answer replaces A's when A's status
is not ``ok`` and B's calibrated confidence is higher (a second look paid for only by the answers that are
not ok), with the share of pairs that need it and the median time of A plus, where it runs, B. A variant
ending in ":swap" registers the target to the source and inverts the answer (other features again: the
backbone's cross-attention runs source first).

The calibration was fitted on answers at 512 superpoints; confidences at other grids are used as they come.
"""
from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import run_meta, write_results  # noqa: E402
from bench.rigid import RRE_MAX, RTE_MAX, errors  # noqa: E402
from bench.rigid_candidates_probe import calibrated_pipeline, probe_splits  # noqa: E402
from service.pipeline import DEFAULT_HYPOTHESES, RegistrationPipeline  # noqa: E402
from service.pipeline.pose import rigid_inverse  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402


def parse_variant(s: str) -> tuple[float, int, bool]:
    """"coarse_voxel:max_superpoints" or "coarse_voxel:max_superpoints:swap" (target registered to source, the
    answer inverted: the backbone's cross-attention is not symmetric, so its features differ)."""
    parts = s.split(":")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "swap"):
        raise ValueError(f"variant {s!r}: coarse_voxel:max_superpoints[:swap]")
    return float(parts[0]), int(parts[1]), len(parts) == 3


def run_variant(pipe: RegistrationPipeline, base_cfg: dict[str, Any], variant: str, p: dict[str, Any]) -> dict[str, Any]:
    """One served registration of pair ``p`` with the superpoint grid and cap of ``variant``."""
    voxel, cap, swap = parse_variant(variant)
    cfg = copy.deepcopy(base_cfg)
    cfg["preprocess"]["coarse_voxel"], cfg["preprocess"]["max_superpoints"] = voxel, cap
    pipe.config = cfg
    t0 = time.perf_counter()
    src, ref = (p["ref"], p["src"]) if swap else (p["src"], p["ref"])
    r = pipe.register(src, ref, seed=0, num_hypotheses=DEFAULT_HYPOTHESES)
    dt = time.perf_counter() - t0
    pipe.config = base_cfg
    rre, rte = errors(rigid_inverse(r.transformation) if swap else r.transformation, p["gt"])
    return {"ok": bool(rre < RRE_MAX and rte < RTE_MAX), "rre_deg": round(rre, 3), "rte_m": round(rte, 4),
            "confidence": r.confidence, "status": r.status, "time_s": round(dt, 3),
            "superpoints": [r.num_superpoints["source"], r.num_superpoints["target"]]}


def second_look(rows: list[dict[str, Any]], a: str, b: str) -> dict[str, Any]:
    """A's answers, replaced by B's where A's status is not ok and B's confidence is higher."""
    ok, runs, times = [], 0, []
    for r in rows:
        ra, rb = r[a], r[b]
        again = ra["status"] != "ok"
        runs += again
        take_b = again and (rb["confidence"] or 0.0) > (ra["confidence"] or 0.0)
        ok.append(rb["ok"] if take_b else ra["ok"])
        times.append(ra["time_s"] + (rb["time_s"] if again else 0.0))
    return {"recall": float(np.mean(ok)), "second_look_share": runs / len(rows), "median_time_s": float(np.median(times))}


def summarise(rows: list[dict[str, Any]], variants: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {"pairs": len(rows)}
    for v in variants:
        out[v] = {"recall": float(np.mean([r[v]["ok"] for r in rows])),
                  "median_time_s": float(np.median([r[v]["time_s"] for r in rows])),
                  "ok_status_share": float(np.mean([r[v]["status"] == "ok" for r in rows]))}
    out["then"] = {f"{a} then {b}": second_look(rows, a, b) for a in variants for b in variants if a != b}
    out["oracle_any"] = float(np.mean([any(r[v]["ok"] for v in variants) for r in rows]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR)
    ap.add_argument("--pairs-per-split", type=int, default=60)
    ap.add_argument("--variants", nargs="+", default=["0.125:512", "0.125:768", "0.125:1024", "0.1:768"],
                    help="coarse_voxel:max_superpoints; the first is the served grid")
    ap.add_argument("--held-out", action="store_true", help="bench/rigid.py's held-out pairs (and the real ones)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    for v in args.variants:
        parse_variant(v)
    pipe = calibrated_pipeline(args.model_dir, args.threads, "the second look compares calibrated confidences")
    base_cfg = copy.deepcopy(pipe.config)
    splits = probe_splits(args.held_out, args.pairs_per_split)
    results: dict[str, Any] = {}
    for name, pairs in splits.items():
        rows = []
        for i, p in enumerate(pairs):
            row = {"name": p["name"], "overlap": round(float(p["overlap"]), 4)}
            row.update({v: run_variant(pipe, base_cfg, v, p) for v in args.variants})
            rows.append(row)
            print(name, i, {v: (row[v]["ok"], row[v]["status"]) for v in args.variants}, flush=True)
        results[name] = {"summary": summarise(rows, args.variants), "per_pair": rows}
        s = results[name]["summary"]
        print(name, {v: round(s[v]["recall"], 3) for v in args.variants}, flush=True)
    out = args.out or ROOT / "bench" / "results" / ("rigid_superpoints_probe" + ("-heldout" if args.held_out else "") + ".json")
    meta = run_meta(pipe.manifest, variants=args.variants, held_out=args.held_out,
                    pairs_per_split=args.pairs_per_split, ort_threads=args.threads)
    write_results({"splits": results, "meta": meta}, out)


if __name__ == "__main__":
    main()
