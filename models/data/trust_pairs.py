"""Pairs for calibrating and measuring trust: overlapping pairs over the whole overlap range plus
deliberately non-overlapping ones (fragments of two different scenes). NumPy only (no torch).

Each pair: {"name", "src", "ref", "gt" (4x4 or None), "overlap", "overlapping"}; the source is moved by a
random rotation and up to 2 m of translation, as in bench/rigid.py.
"""
from __future__ import annotations

from typing import Any, Iterable

import numpy as np

from models.data.synthetic import make_scene_fragments, random_rotation, sample_pairs
from service.pipeline.pose import rigid_inverse, rotation_error_deg


def random_motion(rng: np.random.Generator, max_t: float = 2.0) -> np.ndarray:
    """Uniform rotation and a translation of up to max_t (the benches' motion law): -> (4, 4)."""
    t = np.eye(4)
    t[:3, :3] = random_rotation(rng)
    d = rng.normal(size=3)
    t[:3, 3] = d / np.linalg.norm(d) * rng.uniform(0, max_t)
    return t


def _move(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    return points.astype(np.float64) @ m[:3, :3].T + m[:3, 3]


def trust_pairs(seeds: Iterable[int], count: int, non_overlap_frac: float, rng: np.random.Generator,
                per_scene: int = 3, min_overlap: float = 0.1) -> list[dict[str, Any]]:
    """``count`` pairs, about ``non_overlap_frac`` of them from two different scenes."""
    n_none = int(round(count * non_overlap_frac))
    n_over = count - n_none
    out: list[dict[str, Any]] = []
    prev: list[Any] | None = None
    for seed in seeds:
        if len(out) >= count:
            break
        frags = [f for f in make_scene_fragments(seed) if len(f.points) > 0]
        if sum(p["overlapping"] for p in out) < n_over:
            for p in sample_pairs(frags, np.random.default_rng(seed), per_scene, min_overlap=min_overlap,
                                  scene_seed=seed):
                if sum(q["overlapping"] for q in out) >= n_over:
                    break
                m = random_motion(rng)
                out.append({"name": f"scene{seed}", "src": _move(p.src, m), "ref": p.ref.astype(np.float64),
                            "gt": p.T_src_to_ref @ np.linalg.inv(m), "overlap": float(p.overlap),
                            "overlapping": True})
        if prev and sum(not q["overlapping"] for q in out) < n_none:
            a = prev[int(rng.integers(len(prev)))]
            b = frags[int(rng.integers(len(frags)))]
            out.append({"name": f"scene{seed - 1}-vs-scene{seed}", "src": _move(a.points, random_motion(rng)),
                        "ref": b.points.astype(np.float64), "gt": None, "overlap": 0.0, "overlapping": False})
        prev = frags
    return out


def is_correct(est: np.ndarray, gt: np.ndarray | None, rre_max: float = 15.0, rte_max: float = 0.3) -> bool:
    """The benchmark criterion; a pair without overlap has no correct answer."""
    if gt is None:
        return False
    rre = rotation_error_deg(est[:3, :3], gt[:3, :3])
    return rre < rre_max and float(np.linalg.norm(est[:3, 3] - gt[:3, 3])) < rte_max


def record_passes(pipe: Any) -> list:
    """Every pass ``pipe.register`` runs (the first, and the second look's when it runs), appended to the list
    returned (clear it before each request); for pass_looks."""
    passes: list = []
    once = pipe._register_once

    def recording(*a: Any, **kw: Any) -> Any:
        out = once(*a, **kw)
        passes.append(out[0])
        return out
    pipe._register_once = recording  # type: ignore[method-assign]
    return passes


def pass_looks(passes: list, gt: np.ndarray | None) -> list[dict]:
    """Each pass of one second-look request (record_passes): its trust features, confidence, status, whether
    its pose (source -> target; the second pass's inverted) is correct, and the rotation (deg) / translation (m)
    between it and the first pass's pose. In the rows of export/calibrate.py and bench/trust.py, so that the
    second look's decision can be studied without re-running it."""
    poses = [q.transformation if k == 0 else rigid_inverse(q.transformation) for k, q in enumerate(passes)]
    to_first = rigid_inverse(poses[0])
    out = []
    for q, t in zip(passes, poses):
        d = to_first @ t
        out.append({"features": q.trust_features, "confidence": q.confidence, "status": q.status,
                    "correct": bool(is_correct(t, gt)),
                    "rot_to_first_deg": round(float(rotation_error_deg(d[:3, :3], np.eye(3))), 3),
                    "move_to_first_m": round(float(np.linalg.norm(t[:3, 3] - poses[0][:3, 3])), 4)})
    return out
