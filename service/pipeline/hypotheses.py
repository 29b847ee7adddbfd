"""Pose hypotheses from independent diffusion samples, their ranking and the ambiguity score.

Diff-Reg samples a distribution over matching matrices: each DDIM chain starts from its own x_T and can end
in a different mode (on a symmetric room, the mirrored alignment is one). K chains give K poses. ``rank``
orders them by Open3D-style fitness of the coarse (pre-ICP) pose on the fine clouds, which separates right
from wrong alignments far better than the RANSAC inlier count (measured on the real 3DMatch pair: 0.82 vs
0.15); ``rank_by_confidence`` orders distinct poses by a calibrated confidence the caller computes (the
pipeline's default, README "Hypotheses and ambiguity"). Pure NumPy, no I/O.

``ambiguity`` in [0, 1]: the share of the total hypothesis score held by hypotheses that *disagree* with the
best one (rotation > ``rot_deg`` or translation > ``trans_m`` apart). 0: every chain found the same pose;
near 0.5 or above: at least one other, almost as well-supported, alignment exists and the answer should not
be trusted blindly. With K = 1 it is 0 by definition (nothing to compare).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Hypothesis:
    transform_c: F64          # (4, 4) source -> target in the re-centred frames, before ICP
    score: float              # fitness of transform_c on the fine clouds (share of source points with support)
    inlier_ratio: float       # RANSAC inliers / correspondences of its chain
    num_inliers: int
    chain: int                # which DDIM chain (0..K-1) produced it
    correspondences: F64      # (K, 3) [src superpoint, ref superpoint, confidence] of its chain
    inlier_mask: NDArray[np.bool_]
    warps: list[NDArray[np.float32]]
    matched_mass: float = 0.0 # Sinkhorn mass outside the dustbin: sum(x0_pred) / min(N, M), in [0, 1]


def pose_distance(a: F64, b: F64) -> tuple[float, float]:
    """(4, 4), (4, 4) -> (rotation angle between them in degrees, translation distance)."""
    c = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))), float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


def agrees(a: F64, b: F64, rot_deg: float, trans_m: float) -> bool:
    r, t = pose_distance(a, b)
    return r <= rot_deg and t <= trans_m


def rank(hyps: list[Hypothesis]) -> list[Hypothesis]:
    """Best first: higher score, then more inliers, then lower chain index (deterministic)."""
    return sorted(hyps, key=lambda h: (-h.score, -h.num_inliers, h.chain))


def groups(ranked: list[Hypothesis], rot_deg: float = 10.0, trans_m: float = 0.2) -> list[list[Hypothesis]]:
    """Hypotheses (best first) -> groups of mutually agreeing poses, each led by its best-scored member."""
    out: list[list[Hypothesis]] = []
    for h in ranked:
        for g in out:
            if agrees(g[0].transform_c, h.transform_c, rot_deg, trans_m):
                g.append(h)
                break
        else:
            out.append([h])
    return out


def rank_by_confidence(hyps: list[Hypothesis], confidence: Callable[[Hypothesis, int], float],
                       rot_deg: float = 10.0, trans_m: float = 0.2) -> list[Hypothesis]:
    """Rank by the calibrated confidence of each distinct pose instead of its fitness alone.

    The hypotheses are ranked by score (``rank``) and grouped by agreement (``groups``); each group's leader
    gets ``confidence(leader, group size)`` (service.pipeline.trust on the coarse pose, its support = the group
    size); groups are ordered by it (then by score), members follow their leader. With one group nothing is
    computed (every chain found the same pose) -> the ranked list.
    Why: fitness prefers any alignment that lays large surfaces onto each other (floor onto floor); the
    calibrated features also weigh free-space violations, inlier counts and their extent."""
    gs = groups(rank(hyps), rot_deg, trans_m)
    if len(gs) < 2:
        return [h for g in gs for h in g]
    conf = [confidence(g[0], len(g)) for g in gs]
    order = sorted(range(len(gs)), key=lambda i: (-conf[i], -gs[i][0].score, gs[i][0].chain))
    return [h for i in order for h in gs[i]]


def ambiguity(ranked: list[Hypothesis], rot_deg: float = 10.0, trans_m: float = 0.2) -> float:
    """Score share of hypotheses that disagree with the best (see module doc): ranked list -> [0, 1]."""
    if len(ranked) < 2:
        return 0.0
    scores = np.array([max(h.score, 0.0) for h in ranked])
    if scores.sum() <= 0:
        return 1.0                                                         # no hypothesis has any support
    best = ranked[0].transform_c
    other = np.array([not agrees(best, h.transform_c, rot_deg, trans_m) for h in ranked])
    return float(scores[other].sum() / scores.sum())


def support(ranked: list[Hypothesis], rot_deg: float = 10.0, trans_m: float = 0.2) -> int:
    """How many hypotheses (the best included) agree with the best one."""
    if not ranked:
        return 0
    return int(sum(agrees(ranked[0].transform_c, h.transform_c, rot_deg, trans_m) for h in ranked))
