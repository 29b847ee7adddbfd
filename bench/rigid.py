"""Rigid benchmark: diffreg vs Open3D FPFH + RANSAC (and + ICP) on the same pairs, in one run.

    python bench/rigid.py                        # -> bench/results/rigid.json, bench/results/rigid.png
    python bench/rigid.py --pairs-per-split 20   # quicker

Pairs:
  * real: the five 3DMatch pairs in ../shared/data/real/3dmatch_redkitchen (read at run time, never copied);
    in the "moved" split each source is also moved by --real-motions random rotations and translations of up
    to 2 m (seeded), because these pairs start nearly aligned and an identity answer would pass.
  * synthetic: held-out scenes (models.data.synthetic.TEST_SEEDS, never trained on), split by overlap
    (10-30 % and > 30 %); the source is in a random SO(3) frame plus up to 2 m of translation.
Metrics: registration recall (RRE < 15 deg and RTE < 0.3 m), median RRE / RTE over all pairs and over the
successful ones, inlier ratio of the method's correspondences at 0.1 m, time per pair (s, in-process,
excluding file parsing).
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import add_pipeline_switches, load_average, machine, pyplot, recall_bars, write_results  # noqa: E402

from models.data.trust_pairs import random_motion  # noqa: E402
from service.pipeline import DEFAULT_HYPOTHESES, RegistrationPipeline  # noqa: E402
from service.pipeline.parse import parse_cloud  # noqa: E402
from service.pipeline.pose import apply_transform, fitness_rmse, rotation_error_deg  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402

REAL = ROOT.parent / "shared" / "data" / "real" / "3dmatch_redkitchen"
RRE_MAX, RTE_MAX, INLIER_DIST = 15.0, 0.3, 0.1
COVER_DIST, COVER_POINTS = 0.05, 20_000      # coverage (fitness of a source subsample): within 5 cm (2 x 2.5 cm voxel)


def real_pairs(rng: np.random.Generator, motions: int) -> list[dict[str, Any]]:
    """The real pairs as given (motions=0) or each moved by ``motions`` random motions."""
    meta = json.loads((REAL / "pairs.json").read_text())
    out = []
    for p in meta["pairs"]:
        src0 = parse_cloud((REAL / p["source"]).read_bytes(), p["source"])
        ref = parse_cloud((REAL / p["target"]).read_bytes(), p["target"])
        gt0 = np.asarray(p["T_source_to_target"], dtype=np.float64)
        for k in range(max(1, motions)):
            src, gt, name = src0, gt0, p["name"]
            if motions:
                m = random_motion(rng)
                src, gt, name = apply_transform(m, src0), gt0 @ np.linalg.inv(m), f"{name}+moved{k}"
            # a 3DMatch fragment is in its first camera's frame, so that sensor sat at the origin (moved with it)
            out.append({"name": name, "src": src, "ref": ref, "gt": gt, "overlap": p["overlap_gt_overlap_log"],
                        "src_viewpoint": m[:3, 3].copy() if motions else np.zeros(3), "ref_viewpoint": np.zeros(3)})
    return out


def synthetic_pairs(count: int, lo: float, hi: float, rng: np.random.Generator,
                    seeds: Iterable[int] | None = None) -> list[dict[str, Any]]:
    """``count`` pairs with overlap in [lo, hi), at most 3 per scene, scanning ``seeds`` in order (default: the
    held-out TEST_SEEDS)."""
    from models.data.synthetic import TEST_SEEDS, make_scene_fragments, sample_pairs
    out: list[dict[str, Any]] = []
    for seed in TEST_SEEDS if seeds is None else seeds:
        if len(out) >= count:
            break
        frags = make_scene_fragments(seed)
        for p in sample_pairs(frags, np.random.default_rng(seed), 3, min_overlap=lo, max_overlap=hi, scene_seed=seed):
            if len(out) >= count:
                break
            m = random_motion(rng)
            out.append({"name": f"scene{seed}", "src": apply_transform(m, p.src.astype(np.float64)),
                        "ref": p.ref.astype(np.float64), "gt": p.T_src_to_ref @ np.linalg.inv(m), "overlap": p.overlap,
                        # fragments are fused in their first camera's frame: that sensor's position, moved with it
                        "src_viewpoint": m[:3, 3].copy(), "ref_viewpoint": np.zeros(3)})
    return out


def errors(est: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    return rotation_error_deg(est[:3, :3], gt[:3, :3]), float(np.linalg.norm(est[:3, 3] - gt[:3, 3]))


def inlier_ratio(src: np.ndarray, ref: np.ndarray, corr: np.ndarray, gt: np.ndarray) -> float:
    if len(corr) == 0 or gt is None:        # no ground truth (a non-overlapping pair): nothing is an inlier
        return 0.0
    s = apply_transform(gt, src[corr[:, 0].astype(int)])
    return float((np.linalg.norm(s - ref[corr[:, 1].astype(int)], axis=1) < INLIER_DIST).mean())


def run_diffreg(pipe: RegistrationPipeline, num_steps: int | None, num_hypotheses: int
                ) -> Callable[[dict[str, Any]], dict[str, Any]]:
    def run(p: dict[str, Any]) -> dict[str, Any]:
        t0 = time.perf_counter()
        r = pipe.register(p["src"], p["ref"], num_steps=num_steps, seed=0, num_hypotheses=num_hypotheses)
        dt = time.perf_counter() - t0
        return {"T": r.transformation, "time_s": dt, "ir": inlier_ratio(p["src"], p["ref"], r.correspondences, p["gt"])}
    return run


def fpfh_features(pts: np.ndarray, voxel: float) -> tuple[Any, Any]:
    """Open3D's recipe: voxel grid, normals at 2 voxels, FPFH at 5 voxels: -> (PointCloud, Feature)."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    f = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    return pc, f


def mutual_feature_nn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mutual nearest neighbours in feature space: (n, d), (m, d) -> (K, 2) [i, j].

    Brute force: FPFH sets hold many identical vectors, and scipy's cKDTree overflowed its stack on one."""
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T        # (n, m)
    j, i = d2.argmin(axis=1), d2.argmin(axis=0)
    mutual = np.where(i[j] == np.arange(len(a)))[0]
    return np.stack([mutual, j[mutual]], 1)


def run_open3d(icp: bool, voxel: float = 0.05) -> Callable[[dict[str, Any]], dict[str, Any]]:
    """Open3D's documented global registration recipe (FPFH + RANSAC on features), optional point-to-plane ICP."""
    import open3d as o3d
    reg = o3d.pipelines.registration

    def run(p: dict[str, Any]) -> dict[str, Any]:
        o3d.utility.random.seed(0)
        t0 = time.perf_counter()
        s, fs = fpfh_features(p["src"], voxel)
        r, fr = fpfh_features(p["ref"], voxel)
        res = reg.registration_ransac_based_on_feature_matching(
            s, r, fs, fr, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
            reg.RANSACConvergenceCriteria(100000, 0.999))
        T = np.asarray(res.transformation).copy()
        fitness, rmse = float(res.fitness), float(res.inlier_rmse)
        if icp:
            ri = reg.registration_icp(s, r, 0.4 * voxel * 2, T, reg.TransformationEstimationPointToPlane())
            T, fitness, rmse = np.asarray(ri.transformation).copy(), float(ri.fitness), float(ri.inlier_rmse)
        dt = time.perf_counter() - t0
        # inlier ratio of the feature correspondences (mutual nearest FPFH neighbours)
        corr = mutual_feature_nn(np.asarray(fs.data).T, np.asarray(fr.data).T)
        ir = inlier_ratio(np.asarray(s.points), np.asarray(r.points), corr, p["gt"])
        return {"T": T, "time_s": dt, "ir": ir, "fitness": fitness, "inlier_rmse": rmse}
    return run


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    rre = np.array([r["rre"] for r in rows])
    rte = np.array([r["rte"] for r in rows])
    ok = (rre < RRE_MAX) & (rte < RTE_MAX)
    out: dict[str, Any] = {}
    if rows and "coverage" in rows[0]:
        # failures whose wrong pose lays at least as much of the source on the target as the true pose does:
        # by overlap the geometry prefers the wrong answer (symmetric or repeated structure), so a check of
        # the fit alone cannot reject it
        fits_better = np.array([r["coverage"] >= r["gt_coverage"] for r in rows], dtype=bool)
        out["failed_but_fits_better_than_truth"] = int((~ok & fits_better).sum())
    return {**out, "pairs": len(rows), "recall": float(ok.mean()) if len(rows) else 0.0,
            "median_rre_deg": float(np.median(rre)) if len(rows) else None,
            "median_rte_m": float(np.median(rte)) if len(rows) else None,
            "median_rre_deg_ok": float(np.median(rre[ok])) if ok.any() else None,
            "median_rte_m_ok": float(np.median(rte[ok])) if ok.any() else None,
            "mean_inlier_ratio": float(np.mean([r["ir"] for r in rows])) if rows else 0.0,
            "median_time_s": float(np.median([r["time_s"] for r in rows])) if rows else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR, help="default: the service's")
    ap.add_argument("--pairs-per-split", type=int, default=100)
    ap.add_argument("--num-steps", type=int, default=None, help="DDIM steps (default: the model's)")
    ap.add_argument("--hypotheses", type=int, default=DEFAULT_HYPOTHESES, help="K DDIM chains per pair")
    ap.add_argument("--real-motions", type=int, default=10, help="random motions per real pair (moved split)")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    ap.add_argument("--no-open3d", action="store_true")
    add_pipeline_switches(ap)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "rigid.json")
    args = ap.parse_args()

    pipe = RegistrationPipeline.load(args.model_dir, threads=args.threads)
    pipe.one_shot, pipe.second_look = args.one_shot, args.second_look
    if pipe.calibration_mismatch():
        print(f"warning: {pipe.calibration_mismatch()}", flush=True)
    methods: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
        "diffreg": run_diffreg(pipe, args.num_steps, args.hypotheses)}
    if not args.no_open3d:
        methods["open3d_fpfh_ransac"] = run_open3d(icp=False)
        methods["open3d_fpfh_ransac_icp"] = run_open3d(icp=True)

    rng = np.random.default_rng(2026)
    splits: dict[str, list[dict[str, Any]]] = {}
    if (REAL / "pairs.json").exists():
        splits["real_3dmatch"] = real_pairs(rng, motions=0)
        splits["real_3dmatch_moved"] = real_pairs(rng, motions=args.real_motions)
    else:
        print(f"note: {REAL} not found; real pairs skipped")
    splits["synthetic_overlap_10_30"] = synthetic_pairs(args.pairs_per_split, 0.1, 0.3, rng)
    splits["synthetic_overlap_30_100"] = synthetic_pairs(args.pairs_per_split, 0.3, 1.01, rng)

    first = next(iter(splits.values()))[0]
    for fn in methods.values():          # warm-up (onnxruntime arenas, Open3D's first call): a served process has
        fn(first)                        # done it already, so no method's first pair pays for it
    results: dict[str, Any] = {"splits": {}, "per_pair": {}}
    for split, pairs in splits.items():
        results["splits"][split] = {}
        results["per_pair"][split] = []
        rows_by: dict[str, list[dict[str, Any]]] = {m: [] for m in methods}
        for k, p in enumerate(pairs):
            ref_tree = cKDTree(p["ref"])
            src_sub = np.asarray(p["src"])[::max(1, len(p["src"]) // COVER_POINTS)]
            gt_cov = fitness_rmse(src_sub, ref_tree, p["gt"], COVER_DIST)[0]
            entry: dict[str, Any] = {"name": p["name"], "overlap": round(float(p["overlap"]), 4),
                                     "gt_coverage": round(gt_cov, 4)}
            for mname, fn in methods.items():
                out = fn(p)
                rre, rte = errors(out["T"], p["gt"])
                cov = fitness_rmse(src_sub, ref_tree, out["T"], COVER_DIST)[0]
                rows_by[mname].append({"rre": rre, "rte": rte, "ir": out["ir"], "time_s": out["time_s"],
                                       "coverage": cov, "gt_coverage": gt_cov})
                entry[mname] = {"rre_deg": round(rre, 3), "rte_m": round(rte, 4), "inlier_ratio": round(out["ir"], 4),
                                "time_s": round(out["time_s"], 3), "coverage": round(cov, 4)}
            results["per_pair"][split].append(entry)
            msg = "  ".join(f"{m}: {e['rre_deg']:.1f}deg {e['rte_m']:.2f}m {e['time_s']:.2f}s"
                            for m, e in entry.items() if isinstance(e, dict))
            print(f"[{split} {k + 1}/{len(pairs)}] {p['name']} ov={p['overlap']:.2f}  {msg}", flush=True)
        for mname, rows in rows_by.items():
            results["splits"][split][mname] = summarise(rows)
        print(split, json.dumps(results["splits"][split], indent=1))
    results["meta"] = {"model": pipe.info()["model_name"], "version": pipe.info()["version"],
                       "num_steps": args.num_steps or pipe.info()["default_num_steps"],
                       "num_hypotheses": args.hypotheses, "ort_threads": args.threads,
                       "machine": machine(), "python": platform.python_version(), "load_average_at_end": load_average(),
                       "command": "python bench/rigid.py " + " ".join(sys.argv[1:]),
                       "criteria": f"RRE < {RRE_MAX} deg and RTE < {RTE_MAX} m; inlier at {INLIER_DIST} m"}
    write_results(results, args.out, plot)


def plot(results: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(9, 4))
    recall_bars(ax, results)
    ax.legend(fontsize=8)
    ax.set_title("rigid registration: RRE < 15 deg and RTE < 0.3 m")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
