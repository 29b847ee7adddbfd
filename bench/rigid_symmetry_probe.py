"""Probe: would symmetry candidates rescue the rigid failures? (Measured no; why it is not in the service.)

    python bench/rigid_symmetry_probe.py     # -> bench/results/rigid_symmetry_probe.json

Many wrong answers at low overlap are a half or quarter turn away from the truth (box-like rooms). On the
TRAINING-range pairs of bench/compare_models.py (60 per split, rng 11) this takes the served answer T and, for
each of the 23 non-identity rotations D of the cube group in the target's Manhattan frame Q (dominant plane
normals, fitted by assigning each planar normal to its nearest axis), the rotation Q D Q^T R_T with the
translation that most of the answer's own correspondences vote for (1-point voting, 0.15 m); the 6 whose
coarse fitness is best are refined by point-to-plane ICP (0.15 m, then 0.05 m). Reported per split: recall
of the served answers; with an oracle that knows which candidate (if any) is right; and when the candidate of
best fitness (5 cm) replaces the answer whenever it fits better.
"""
from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.common import run_meta, write_results  # noqa: E402
from bench.compare_models import SPLITS, train_range_pairs  # noqa: E402
from bench.nonrigid_probes import voxel_pick  # noqa: E402
from bench.rigid import RRE_MAX, RTE_MAX, errors  # noqa: E402
from service.pipeline import RegistrationPipeline  # noqa: E402
from service.pipeline.pose import batched_kabsch, fitness_rmse, icp_point_to_plane, make_transform  # noqa: E402
from service.pipeline.preprocess import pca_frames  # noqa: E402
from service.settings import DEFAULT_MODEL_DIR  # noqa: E402

CUBE = [m for m in (np.diag(s) @ np.eye(3)[list(p)] for p in itertools.permutations(range(3))
                    for s in itertools.product([1.0, -1.0], repeat=3)) if np.linalg.det(m) > 0.5]
VOTE_RADIUS, TOP = 0.15, 6


def manhattan_frame(points: np.ndarray, voxel: float = 0.05, k: int = 16) -> np.ndarray:
    """Columns = the cloud's three dominant orthogonal plane normals (10 rounds of assign-to-axis + Kabsch)."""
    pts = points[voxel_pick(points, voxel)]
    _, nb = cKDTree(pts).query(pts, k=k)
    n, ev = pca_frames(pts[nb])
    n = n[ev[:, 0] < 0.1 * ev[:, 1]]                                   # planar neighbourhoods only
    _, q = np.linalg.eigh(n.T @ n)
    rows = np.arange(len(n))
    for _ in range(10):
        loc = n @ q
        a = np.abs(loc).argmax(1)
        e = np.zeros_like(n)
        e[rows, a] = np.sign(loc[rows, a])
        good = np.abs(loc[rows, a]) > np.cos(np.radians(25))
        q = batched_kabsch(e[None, good], n[None, good])[0][0]
    return q


def candidates(t0: np.ndarray, src: np.ndarray, ref: np.ndarray, corr: np.ndarray) -> list[np.ndarray]:
    q = manhattan_frame(ref)
    s_pts, r_pts = src[corr[:, 0]], ref[corr[:, 1]]
    out = []
    for d in CUBE:
        if np.allclose(d, np.eye(3)):
            continue
        r = q @ d @ q.T @ t0[:3, :3]
        t = r_pts - s_pts @ r.T
        votes = np.array([len(x) for x in cKDTree(t).query_ball_point(t, VOTE_RADIUS)])
        near = np.linalg.norm(t - t[votes.argmax()], axis=1) < VOTE_RADIUS
        out.append(make_transform(r, t[near].mean(0)))
    return out


def ok(t: np.ndarray, gt: np.ndarray) -> bool:
    rre, rte = errors(t, gt)
    return bool(rre < RRE_MAX and rte < RTE_MAX)


def probe(pipe: RegistrationPipeline, p: dict[str, Any]) -> dict[str, Any]:
    r = pipe.register(p["src"], p["ref"], seed=0)
    fine, coarse = voxel_pick(p["src"], 0.025), voxel_pick(p["src"], 0.05)
    ref_d = p["ref"][voxel_pick(p["ref"], 0.025)]
    tree = cKDTree(ref_d)
    src_f, src_c = p["src"][fine], p["src"][coarse]
    cands = candidates(r.transformation, p["src"], p["ref"], r.correspondences[:, :2].astype(int))
    scored = sorted(cands, key=lambda t: -fitness_rmse(src_c, tree, t, 0.1)[0])[:TOP]
    refined = [icp_point_to_plane(src_c, tree, ref_d, icp_point_to_plane(src_c, tree, ref_d, t, 0.15, 10), 0.05, 20)
               for t in scored]
    fits = [fitness_rmse(src_f, tree, t, 0.05)[0] for t in refined]
    f0 = fitness_rmse(src_f, tree, r.transformation, 0.05)[0]
    best = int(np.argmax(fits))
    served = ok(r.transformation, p["gt"])
    return {"served": served, "oracle": served or any(ok(t, p["gt"]) for t in cands + refined),
            "best_fit": ok(refined[best], p["gt"]) if fits[best] > f0 else served, "status": r.status}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=DEFAULT_MODEL_DIR)
    ap.add_argument("--pairs-per-split", type=int, default=60)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "rigid_symmetry_probe.json")
    args = ap.parse_args()
    pipe = RegistrationPipeline.load(args.model_dir, threads=args.threads)
    rng = np.random.default_rng(11)
    out: dict[str, Any] = {"splits": {}}
    for name, (lo, hi, first) in SPLITS.items():
        rows = [probe(pipe, p) for p in train_range_pairs(args.pairs_per_split, lo, hi, first, rng)]
        out["splits"][name] = {k: round(float(np.mean([r[k] for r in rows])), 4) for k in ("served", "oracle", "best_fit")}
        out["splits"][name]["pairs"] = len(rows)
        print(name, out["splits"][name], flush=True)
    out["meta"] = run_meta(pipe.manifest, top=TOP, vote_radius_m=VOTE_RADIUS)
    write_results(out, args.out)


if __name__ == "__main__":
    main()
