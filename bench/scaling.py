"""Scaling: time per stage and peak memory from 10 k to 2 M points per cloud.

    python bench/scaling.py                     # -> bench/results/scaling.json, bench/results/scaling.png

Clouds: the real 3DMatch pair (cloud_bin_1 -> cloud_bin_0, ../shared/data/real) resampled to n points per
cloud (with replacement, 3 mm jitter; above its native ~260 k points that is a denser scan of the same room),
sent through the whole in-process request path: binary PLY bytes -> parse -> pipeline (default settings).
Each size runs in a fresh subprocess so its peak RSS (ru_maxrss) is its own; ``peak_rss_mb_by_stage`` is the
peak reached by the end of each stage (parse, preprocess, backbone, denoise / pose, refine). Without the real data, a
synthetic held-out scene is used instead (the JSON says which).
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import load_average, machine, write_results  # noqa: E402
REAL = ROOT.parent / "shared" / "data" / "real" / "3dmatch_redkitchen"
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402

SIZES = (10_000, 50_000, 200_000, 500_000, 1_000_000, 2_000_000)


def base_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    from service.pipeline.parse import parse_cloud
    if (REAL / "pairs.json").exists():
        p = json.loads((REAL / "pairs.json").read_text())["pairs"][0]
        s = parse_cloud((REAL / p["source"]).read_bytes(), p["source"])
        r = parse_cloud((REAL / p["target"]).read_bytes(), p["target"])
        return s, r, np.asarray(p["T_source_to_target"]), f"real 3DMatch {p['name']}"
    from models.data.synthetic import TEST_SEEDS, make_scene_fragments, sample_pairs
    seed = TEST_SEEDS.start
    pr = sample_pairs(make_scene_fragments(seed), np.random.default_rng(seed), 1, min_overlap=0.5, scene_seed=seed)[0]
    return pr.src.astype(np.float64), pr.ref.astype(np.float64), pr.T_src_to_ref, f"synthetic scene {seed}"


def ply(points: np.ndarray) -> bytes:
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\nproperty float x\n"
            "property float y\nproperty float z\nend_header\n").encode()
    return head + points.astype("<f4").tobytes()


def one(n: int, model_dir: Path, threads: int) -> dict[str, Any]:
    """Runs in the child process: one registration at n points per cloud."""
    from service.pipeline import RegistrationPipeline
    from service.pipeline.parse import parse_cloud
    from service.pipeline.pose import rotation_error_deg
    s0, r0, gt, source = base_pair()
    rng = np.random.default_rng(n)
    s = s0[rng.integers(0, len(s0), n)] + rng.normal(0, 0.003, (n, 3))
    r = r0[rng.integers(0, len(r0), n)] + rng.normal(0, 0.003, (n, 3))
    bs, br = ply(s), ply(r)
    del s, r, s0, r0
    pipe = RegistrationPipeline.load(model_dir, threads)
    # warm-up: onnxruntime allocates its arenas on the first runs; a served process has done that already
    pipe.register(parse_cloud(bs, "s.ply")[:20_000], parse_cloud(br, "r.ply")[:20_000])
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    src = parse_cloud(bs, "s.ply")
    ref = parse_cloud(br, "r.ply")
    parse_ms = (time.perf_counter() - t0) * 1000
    peak: dict[str, float] = {"parse": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    cur = ["parse"]

    def progress(stage: str, done: int, total: int) -> None:   # peak RSS when each stage has finished
        if stage != cur[0]:
            peak[cur[0]] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            cur[0] = stage
    res = pipe.register(src, ref, progress=progress)
    peak[cur[0]] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rre = rotation_error_deg(res.transformation[:3, :3], gt[:3, :3])
    rte = float(np.linalg.norm(res.transformation[:3, 3] - gt[:3, 3]))
    return {"points_per_cloud": n, "upload_mb_per_cloud": round(len(bs) / 2**20, 2), "data": source,
            "timings_ms": {"parse": round(parse_ms, 1), **res.timings_ms},
            "total_ms_with_parse": round(parse_ms + res.timings_ms["total"], 1),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "rss_after_load_mb": round(rss0, 1),
            "peak_rss_mb_by_stage": {k: round(v, 1) for k, v in peak.items()},
            "num_superpoints": res.num_superpoints, "rre_deg": round(rre, 3), "rte_m": round(rte, 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR, help="default: the service's")
    ap.add_argument("--sizes", type=int, nargs="*", default=list(SIZES))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "scaling.json")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(one(args.child, args.model_dir, args.threads)))
        return
    rows = []
    for n in args.sizes:
        out = subprocess.run([sys.executable, __file__, "--child", str(n), "--model-dir", str(args.model_dir),
                              "--threads", str(args.threads)], capture_output=True, text=True, check=True)
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"{n:>9,d} pts/cloud: total {row['total_ms_with_parse']:8.0f} ms  peak RSS {row['peak_rss_mb']:7.0f} MB  "
              f"RRE {row['rre_deg']:.2f} deg  {row['timings_ms']}", flush=True)
    res = {"rows": rows, "meta": {"command": "python bench/scaling.py " + " ".join(sys.argv[1:]),
                                  "model_dir": str(args.model_dir.relative_to(ROOT) if args.model_dir.is_relative_to(ROOT)
                                                   else args.model_dir),
                                  "machine": machine(), "load_average_at_end": load_average(),
                                  "ort_threads": args.threads}}
    write_results(res, args.out, plot)


def plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = res["rows"]
    n = [r["points_per_cloud"] for r in rows]
    skip = {"total"} | ({"denoise", "pose"} if "chains" in rows[0]["timings_ms"] else set())   # inside "chains"
    stages = [k for k in rows[0]["timings_ms"] if k not in skip]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    bottom = np.zeros(len(rows))
    for st in stages:
        v = np.array([r["timings_ms"].get(st, 0.0) for r in rows]) / 1000
        a.bar(range(len(rows)), v, bottom=bottom, label=st)
        bottom += v
    a.set_xticks(range(len(rows)), [f"{x / 1000:.0f}k" if x < 1e6 else f"{x / 1e6:.0f}M" for x in n])
    a.set_xlabel("points per cloud")
    a.set_ylabel("seconds (stacked stages)")
    a.legend(fontsize=7)
    a.set_title("time per request stage")
    for st in ("parse", "preprocess", "denoise"):
        b.plot(n, [r.get("peak_rss_mb_by_stage", {}).get(st, np.nan) for r in rows], "o--", label=f"after {st}")
    b.plot(n, [r["peak_rss_mb"] for r in rows], "o-", label="end of request")
    b.legend(fontsize=7)
    b.set_xscale("log")
    b.set_xlabel("points per cloud")
    b.set_ylabel("peak RSS (MB)")
    b.set_title("peak memory of the process")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
