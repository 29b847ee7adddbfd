"""Non-rigid benchmark (4DMatch metrics): diffreg S=1 vs S=20 vs FPFH mutual-NN vs a rigid fit, same pairs.

    python bench/nonrigid.py                       # -> bench/results/nonrigid.json, bench/results/nonrigid.png
    python bench/nonrigid.py --pairs-per-split 20  # quicker

Pairs: held-out deforming sequences (models.data.deforming.TEST_SEEDS, never trained on), at most 2 pairs per
sequence in different deformation states, split like 4DMatch (overlap >= 45 %) and 4DLoMatch (15-45 %).
Units are metres at the scale of DeformingThings4D (shapes 0.6-2 m), as in 4DMatch.

Metrics (Lepard / Diff-Reg protocol; ``src_warped`` is the GT position of each source point in the target):
  IR     share of predicted correspondences (i, j) with |src_warped[i] - ref[j]| < 0.04 m
  NFMR   over the metric points (source points in the overlap, <= 2000 per pair): share whose position,
         interpolated from the predicted correspondences as anchors (inverse distance over the 3 nearest,
         anchors beyond 0.1 m get no weight), is within 0.04 m of the truth; a point with no anchor within
         0.1 m counts as not recovered (stricter than the official code, which then blends far anchors)
  EPE, AccS, AccR, OR   on the dense flow each method returns for the same metric points: mean end-point
         error; share with error < 2.5 cm or < 5 % of the GT flow; < 5 cm or < 5 %; share with > 30 % error
Methods:
  diffreg_s1 / diffreg_s20   the service's NonRigidPipeline (ONNX + NumPy) with S = 1 / 20 DDIM steps
  fpfh_mnn     Open3D FPFH (voxel 2 cm) mutual nearest neighbours in feature space as the correspondences,
               dense flow interpolated from them exactly as diffreg's (rigid RANSAC fit where unsupported)
  rigid_fit    Open3D FPFH + RANSAC rigid registration (+ point-to-plane ICP); flow = T p - p
Also: median wall time of POST /register (mode=nonrigid, in-process app, JSON answer included) on a 50 k-point
source, over --timing-runs runs.
"""
from __future__ import annotations

import argparse
import io
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import machine, pyplot, write_results  # noqa: E402

from bench.rigid import fpfh_features, mutual_feature_nn  # noqa: E402
from models.data.deforming import MATCH_SPLITS, TEST_SEEDS, DeformPair, pairs_in_range  # noqa: E402
from service.pipeline.nonrigid import NonRigidPipeline, interpolate_flow  # noqa: E402
from service.pipeline.pose import apply_transform, ransac_rigid  # noqa: E402
from service.settings import DEFAULT_NONRIGID_MODEL_DIR  # noqa: E402

INLIER, NFMR_RADIUS, ANCHOR_MAX, METRIC_POINTS = 0.04, 0.04, 0.1, 2000
FPFH_VOXEL = 0.02


def test_pairs(lo: float, hi: float, count: int, seeds: range = TEST_SEEDS) -> list[DeformPair]:
    """``count`` pairs with overlap in [lo, hi), at most 2 per sequence, scanning ``seeds`` in order."""
    out: list[DeformPair] = []
    for seed in seeds:
        if len(out) >= count:
            break
        out += pairs_in_range(seed, lo, hi, min(2, count - len(out)), np.random.default_rng(seed))
    return out


def metric_index(p: DeformPair) -> np.ndarray:
    """Source points in the overlap (GT position has a target point within 2 cm), <= METRIC_POINTS of them."""
    d, _ = cKDTree(p.ref).query(p.src_warped, k=1, distance_upper_bound=0.02)
    idx = np.nonzero(np.isfinite(d))[0]
    return idx[:: max(1, len(idx) // METRIC_POINTS)][:METRIC_POINTS]


def correspondence_metrics(p: DeformPair, corr: np.ndarray, flow: np.ndarray) -> dict[str, float]:
    """corr (K, 2) input indices [src, ref]; flow (n, 3) dense flow of the method -> the 4DMatch metrics."""
    mi = metric_index(p)
    gt = p.src_warped[mi]
    out: dict[str, float] = {"num_correspondences": float(len(corr))}
    if len(corr):
        i, j = corr[:, 0].astype(int), corr[:, 1].astype(int)
        out["ir"] = float(np.mean(np.linalg.norm(p.src_warped[i] - p.ref[j], axis=1) < INLIER))
        anchors, aflow = p.src[i], p.ref[j] - p.src[i]
        nan = np.full((len(mi), 3), np.nan)
        est, ok = interpolate_flow(p.src[mi], anchors, aflow, 3, ANCHOR_MAX, nan)
        err = np.linalg.norm(p.src[mi] + est - gt, axis=1)
        out["nfmr"] = float(np.mean(ok & (np.nan_to_num(err, nan=np.inf) < NFMR_RADIUS)))
    else:
        out["ir"], out["nfmr"] = 0.0, 0.0
    e = np.linalg.norm(p.src[mi] + flow[mi] - gt, axis=1)
    rel = e / np.maximum(np.linalg.norm(gt - p.src[mi], axis=1), 1e-9)
    out.update(epe=float(e.mean()), acc_s=float(np.mean((e < 0.025) | (rel < 0.05))),
               acc_r=float(np.mean((e < 0.05) | (rel < 0.05))), outlier=float(np.mean(rel > 0.3)))
    return out


def run_diffreg(pipe: NonRigidPipeline, steps: int) -> Callable[[DeformPair], dict[str, Any]]:
    def run(p: DeformPair) -> dict[str, Any]:
        t0 = time.perf_counter()
        r = pipe.register(p.src, p.ref, num_steps=steps)
        dt = time.perf_counter() - t0
        return {"corr": r.correspondences[:, :2].astype(int), "flow": r.flow.astype(np.float64), "time_s": dt}
    return run


def run_fpfh_mnn(p: DeformPair) -> dict[str, Any]:
    t0 = time.perf_counter()
    s, fs = fpfh_features(p.src, FPFH_VOXEL)
    r, fr = fpfh_features(p.ref, FPFH_VOXEL)
    sp, rp = np.asarray(s.points), np.asarray(r.points)
    c = mutual_feature_nn(np.asarray(fs.data).T, np.asarray(fr.data).T)
    a, b = sp[c[:, 0]], rp[c[:, 1]]
    rr = ransac_rigid(a, b, np.ones(len(a)), INLIER, 20000, np.random.default_rng(0))
    fallback = apply_transform(rr.transform_src_to_ref, p.src) - p.src
    flow, _ = interpolate_flow(p.src, a, b - a, 3, ANCHOR_MAX, fallback)
    dt = time.perf_counter() - t0
    # report correspondences as input indices (nearest input point of each voxel point), like the service
    corr = np.stack([cKDTree(p.src).query(a)[1], cKDTree(p.ref).query(b)[1]], 1)
    return {"corr": corr, "flow": flow, "time_s": dt}


def run_rigid_fit(p: DeformPair) -> dict[str, Any]:
    import open3d as o3d
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(0)
    t0 = time.perf_counter()
    s, fs = fpfh_features(p.src, FPFH_VOXEL)
    r, fr = fpfh_features(p.ref, FPFH_VOXEL)
    res = reg.registration_ransac_based_on_feature_matching(
        s, r, fs, fr, True, 2 * FPFH_VOXEL, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(2 * FPFH_VOXEL)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    ri = reg.registration_icp(s, r, 2 * FPFH_VOXEL, res.transformation, reg.TransformationEstimationPointToPlane())
    t = np.asarray(ri.transformation)
    flow = apply_transform(t, p.src) - p.src
    dt = time.perf_counter() - t0
    # its correspondences: each source point with its nearest target point after the rigid fit
    d, j = cKDTree(p.ref).query(apply_transform(t, p.src), k=1)
    keep = np.nonzero(d < 2 * FPFH_VOXEL)[0][::10]
    return {"corr": np.stack([keep, j[keep]], 1), "flow": flow, "time_s": dt}


def summarise(rows: list[dict[str, float]]) -> dict[str, float]:
    keys = ("ir", "nfmr", "epe", "acc_s", "acc_r", "outlier", "num_correspondences")
    out = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    out["median_time_s"] = float(np.median([r["time_s"] for r in rows]))
    out["pairs"] = len(rows)
    return out


def request_timing(model_dir: Path, runs: int, threads: int) -> dict[str, Any]:
    """Median wall time of POST /register mode=nonrigid with a 50 k-point source, through the real app."""
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings
    p = test_pairs(*MATCH_SPLITS["4dmatch"], 1)[0]
    rng = np.random.default_rng(0)
    reps = -(-50_000 // len(p.src))
    src = (np.repeat(p.src, reps, axis=0) + rng.normal(0, 0.002, (len(p.src) * reps, 3)))[:50_000]

    def npy(a: np.ndarray) -> bytes:
        b = io.BytesIO()
        np.save(b, a.astype(np.float32))
        return b.getvalue()

    times, sizes = [], []
    app = create_app(Settings(nonrigid_model_dir=model_dir, ort_threads=threads))
    with TestClient(app) as c:
        for k in range(runs + 1):
            t0 = time.perf_counter()
            r = c.post("/register", files={"source": ("s.npy", npy(src)), "target": ("t.npy", npy(p.ref))},
                       data={"mode": "nonrigid"})
            dt = time.perf_counter() - t0
            assert r.status_code == 200, r.text
            body = r.json()
            assert len(body["flow"]) == len(src)
            if k:                                            # the first call warms the sessions up
                times.append(dt)
                sizes.append(len(r.content))
    return {"source_points": len(src), "target_points": len(p.ref), "runs": runs,
            "median_s": float(np.median(times)), "p90_s": float(np.percentile(times, 90)),
            "response_mb": float(np.median(sizes) / 1e6), "stage_ms_last": body["timings_ms"], "ort_threads": threads}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_NONRIGID_MODEL_DIR)
    ap.add_argument("--pairs-per-split", type=int, default=60)
    ap.add_argument("--steps", type=int, nargs="+", default=[1, 20], help="diffreg DDIM steps to compare")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--timing-runs", type=int, default=7)
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "nonrigid.json")
    args = ap.parse_args()

    pipe = NonRigidPipeline.load(args.model_dir, threads=args.threads)
    methods: dict[str, Callable[[DeformPair], dict[str, Any]]] = {
        f"diffreg_s{s}": run_diffreg(pipe, s) for s in args.steps}
    if not args.no_open3d:
        methods["fpfh_mnn"] = run_fpfh_mnn
        methods["rigid_fit"] = run_rigid_fit
    results: dict[str, Any] = {"splits": {}, "per_pair": {}}
    for split, (lo, hi) in MATCH_SPLITS.items():
        pairs = test_pairs(lo, hi, args.pairs_per_split)
        rows: dict[str, list[dict[str, float]]] = {m: [] for m in methods}
        results["per_pair"][split] = []
        for k, p in enumerate(pairs):
            entry: dict[str, Any] = {"seed": p.seed, "kind": p.kind, "overlap": round(p.overlap, 4)}
            for m, fn in methods.items():
                out = fn(p)
                met = correspondence_metrics(p, out["corr"], out["flow"])
                met["time_s"] = out["time_s"]
                rows[m].append(met)
                entry[m] = {k2: round(v, 4) for k2, v in met.items()}
            results["per_pair"][split].append(entry)
            msg = "  ".join(f"{m}: IR {e['ir']:.2f} NFMR {e['nfmr']:.2f} EPE {e['epe']:.3f}"
                            for m, e in entry.items() if isinstance(e, dict))
            print(f"[{split} {k + 1}/{len(pairs)}] seq {p.seed} {p.kind} ov={p.overlap:.2f}  {msg}", flush=True)
        results["splits"][split] = {m: summarise(r) for m, r in rows.items()}
        print(split, json.dumps(results["splits"][split], indent=1))
    if args.timing_runs:
        results["request_timing_50k"] = request_timing(args.model_dir, args.timing_runs, args.threads)
        print("request timing", results["request_timing_50k"])
    info = pipe.info()
    results["meta"] = {"model": info["model_name"], "version": info["version"], "steps": args.steps,
                       "ort_threads": args.threads, "match_threshold": pipe.flow_cfg["match_threshold"],
                       "machine": machine(),
                       "python": platform.python_version(), "command": "python bench/nonrigid.py " + " ".join(sys.argv[1:]),
                       "criteria": f"IR at {INLIER} m, NFMR at {NFMR_RADIUS} m (anchors within {ANCHOR_MAX} m)"}
    write_results(results, args.out, plot)


def plot(results: dict[str, Any], path: Path) -> None:
    """NFMR and AccR against overlap (all pairs of both splits, binned), one line per method."""
    plt = pyplot()
    if plt is None:
        return
    entries = [e for split in results["per_pair"].values() for e in split]
    methods = [m for m in entries[0] if isinstance(entries[0][m], dict)]
    edges = np.array([0.15, 0.3, 0.45, 0.6, 0.75, 1.01])
    mids = (edges[:-1] + edges[1:]) / 2
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, title in ((axes[0], "nfmr", "NFMR (anchors -> metric points, 4 cm)"),
                           (axes[1], "acc_r", "AccR of the dense flow (< 5 cm or 5 %)")):
        for m in methods:
            ov = np.array([e["overlap"] for e in entries])
            v = np.array([e[m][key] for e in entries])
            ys = [v[(ov >= a) & (ov < b)].mean() * 100 if ((ov >= a) & (ov < b)).any() else np.nan
                  for a, b in zip(edges[:-1], edges[1:])]
            ax.plot(mids, ys, marker="o", label=m)
        ax.set_xlabel("overlap")
        ax.set_ylabel("%")
        ax.set_ylim(0, 100)
        ax.set_title(title, fontsize=10)
        ax.axvline(0.45, color="gray", lw=0.5, ls="--")
    axes[0].legend(fontsize=8)
    fig.suptitle("non-rigid: held-out deforming shapes (left of the dashed line: 4DLoMatch-like)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
