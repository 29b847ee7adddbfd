"""Training pairs of the non-rigid model, from ``models.data.deforming`` sequences.

Like ``models.data.dataset`` (rigid): ``build_deform_cache`` preprocesses the fragments of each sequence once
(``cache/deform-<split>/seq_<seed>.npz``); ``DeformPairSampler`` draws pairs in fresh random frames. What
differs is the ground truth: each cached superpoint carries its world position in *every* deformation state
(its own position plus the inverse-distance blend of the flows of its 3 nearest samples, the official
``blend_scene_flow``), so E_0 for a pair (i, j) is the mutual-NN match of source superpoints moved to the
target's state against the target superpoints.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from scipy.spatial import cKDTree

from models.config import PreprocessConfig
from models.data.dataset import PairSampler, TrainPair, _rotated, run_jobs, save_npz
from models.data.deforming import fragment_pair, make_deform_fragments
from models.data.synthetic import random_rotation
from service.pipeline.pose import weighted_procrustes
from service.pipeline.preprocess import mutual_nn_matches, prepare_cloud

NUM_FRAGMENTS = 8


def blend_flow(query: np.ndarray, support: np.ndarray, support_flow: np.ndarray, k: int = 3) -> np.ndarray:
    """Inverse-distance blend of the flows of the k nearest support points: (q, 3) -> (q, 3) (or (S, q, 3))."""
    d, idx = cKDTree(support).query(query, k=k)
    w = 1.0 / (d + 1e-6)
    w /= w.sum(1, keepdims=True)
    return np.einsum("qk,...qkd->...qd", w, support_flow[..., idx, :])


def _seq_file(cache_dir: Path, seed: int) -> Path:
    return cache_dir / f"seq_{seed}.npz"


def build_sequence(seed: int, pre: dict[str, Any], cache_dir: Path) -> Path:
    out = _seq_file(cache_dir, seed)
    if out.exists():
        return out
    seq, frags = make_deform_fragments(seed, NUM_FRAGMENTS)
    arrays: dict[str, np.ndarray] = {}
    for f_i, fr in enumerate(frags):
        center = fr.points.mean(0) if len(fr.points) else np.zeros(3)
        ci = prepare_cloud(fr.points - center, pre)
        t_c = np.eye(4)
        t_c[:3, 3] = center
        t_w = fr.T_cam_to_world @ t_c                                      # centred camera frame -> world
        arrays[f"T{f_i}"] = t_w
        arrays[f"pc{f_i}"], arrays[f"patch{f_i}"], arrays[f"pt{f_i}"] = ci.points_c, ci.patch_feats, ci.point_feats
        arrays[f"nc{f_i}"] = ci.normals_c
        arrays[f"state{f_i}"] = np.array(fr.state)
        # world position of every superpoint in every state: own position + blended sample flow
        own = ci.points_c.astype(np.float64) @ t_w[:3, :3].T + t_w[:3, 3]
        sample_world = seq.states[fr.state][fr.canon]                     # (n, 3)
        flows = seq.states[:, fr.canon] - sample_world[None]              # (S, n, 3)
        arrays[f"W{f_i}"] = (own[None] + blend_flow(own, sample_world, flows)).astype(np.float32)
    pairs = []
    for i in range(len(frags)):
        for j in range(len(frags)):
            if i != j and len(frags[i].points) and len(frags[j].points):
                ov = fragment_pair(seq, frags, i, j).overlap
                if ov >= 0.1:
                    pairs.append((i, j, ov))
    arrays["pairs"] = np.array(pairs, dtype=np.float64).reshape(-1, 3)
    arrays["num_fragments"] = np.array(len(frags))
    return save_npz(out, arrays)


def _build_one(args: tuple[int, dict[str, Any], str]) -> str:
    return str(build_sequence(args[0], args[1], Path(args[2])))


def build_deform_cache(seeds: Iterable[int], pre: PreprocessConfig, cache_dir: Path, workers: int = 2,
                       desc: str = "sequences") -> list[Path]:
    seeds = list(seeds)
    pre_d = dataclasses.asdict(pre)
    todo = [(s, pre_d, str(cache_dir)) for s in seeds if not _seq_file(cache_dir, s).exists()]
    run_jobs(_build_one, todo, workers, desc, "seq")
    return [_seq_file(cache_dir, s) for s in seeds]


class DeformPairSampler(PairSampler):
    """Pairs of deformed partial views; ``TrainPair.src_warped`` holds the GT source superpoints in the target
    frame and ``transform_src_to_ref`` their best rigid fit (for reference only)."""

    def __init__(self, files: list[Path], match_radius: float,
                 bins: tuple[tuple[float, float], ...] = ((0.1, 0.45), (0.45, 0.7), (0.7, 1.01))) -> None:
        super().__init__(files, match_radius, bins)

    def get(self, f_i: int, i: int, j: int, ov: float, rng: np.random.Generator) -> TrainPair:
        z = self._scene(f_i)
        r_s, r_r = random_rotation(rng), random_rotation(rng)
        src, ref = _rotated(self._fragment(z, i), r_s), _rotated(self._fragment(z, j), r_r)
        inv_j = np.linalg.inv(z[f"T{j}"])
        warped_world = z[f"W{i}"][int(z[f"state{j}"])].astype(np.float64)  # (N, 3), the target's state
        warped = (warped_world @ inv_j[:3, :3].T + inv_j[:3, 3]) @ r_r.T  # in the rotated target frame
        matches = mutual_nn_matches(warped, ref.points_c.astype(np.float64), self.match_radius)
        fit = weighted_procrustes(src.points_c.astype(np.float64), warped, np.ones(len(warped)))
        return TrainPair(src, ref, fit, matches, ov, src_warped=warped)
