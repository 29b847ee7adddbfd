"""Side-by-side time on the real 3DMatch pairs: diffreg's whole in-process request vs Open3D FPFH + RANSAC.

    python bench/real_timing.py          # -> bench/results/real_timing.json

One run per pair is noisy on a 2-core machine (+-10 %), so each of the five pairs (as given, full resolution,
../shared/data/real read at run time) is timed ``--runs`` times, the methods interleaved (diffreg, Open3D,
diffreg, ...) so that both see the same machine state, after one warm-up call each. Reported: each pair's
median per method, the median over the pairs of those, and on how many pairs diffreg is not slower.
diffreg runs with the service defaults (2 ORT threads, K = 3 chains escalating to 8 when the answer is not
ok), in process from parsed points, as bench/rigid.py; Open3D as bench/rigid.py's run_open3d.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import add_pipeline_switches, run_meta, write_results  # noqa: E402
from bench.rigid import REAL, real_pairs, run_diffreg, run_open3d  # noqa: E402
from service.pipeline import DEFAULT_HYPOTHESES, RegistrationPipeline  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    add_pipeline_switches(ap, one_shot=False)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "real_timing.json")
    args = ap.parse_args()
    if not (REAL / "pairs.json").exists():
        sys.exit(f"{REAL} not found: this benchmark needs the real pairs")
    pipe = RegistrationPipeline.load(args.model_dir, threads=args.threads)
    pipe.second_look = args.second_look
    methods = {"diffreg": run_diffreg(pipe, None, DEFAULT_HYPOTHESES), "open3d_fpfh_ransac": run_open3d(icp=False)}
    pairs = real_pairs(np.random.default_rng(2026), motions=0)
    for fn in methods.values():
        fn(pairs[0])                                                   # warm-up
    rows: list[dict[str, Any]] = []
    for p in pairs:
        times: dict[str, list[float]] = {m: [] for m in methods}
        for _ in range(args.runs):
            for m, fn in methods.items():
                times[m].append(fn(p)["time_s"])
        row = {"name": p["name"], **{m: {"median_s": float(np.median(t)), "runs_s": [round(x, 4) for x in t]}
                                     for m, t in times.items()}}
        rows.append(row)
        print(p["name"], {m: round(row[m]["median_s"], 3) for m in methods}, flush=True)
    summary = {m: {"median_over_pairs_s": float(np.median([r[m]["median_s"] for r in rows]))} for m in methods}
    summary["pairs_diffreg_not_slower"] = int(sum(r["diffreg"]["median_s"] <= r["open3d_fpfh_ransac"]["median_s"]
                                                  for r in rows))
    summary["pairs"] = len(rows)
    print(summary)
    meta = run_meta(pipe.manifest, runs_per_pair=args.runs, ort_threads=args.threads, second_look=args.second_look)
    write_results({"summary": summary, "per_pair": rows, "meta": meta}, args.out)


if __name__ == "__main__":
    main()
