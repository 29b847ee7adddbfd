"""RGB-only pose from a 2-D / 3-D soft correspondence matrix: hypothesise with P3P, verify with the whole plan.

The route "matching" used to take the plan's mutual maxima and give them to OpenCV's RANSAC, which ranks poses
by their count of inliers. With the matches the i2c model gives today (10-20 % inliers) that ranking is what
lost the pose: on 60 development samples (``bench/i2c_matching_probe.py``, diffreg-i2c 0.2.0) RANSAC on the
mutual maxima registered 2 (3 %), this module 12 (20 %), and one of the hypotheses it scores was right for 23
(38 %, the probe's ``plan_oracle``). So this module keeps many hypotheses and asks the plan, not the top
matches only, which one it supports:

1. candidates: every patch's ``per_row`` heaviest superpoints, with their plan mass;
2. hypotheses: minimal sets of three candidates from three different patches, drawn in proportion to the mass
   (PROSAC's idea: good matches first), solved by AP3P (up to four poses each);
3. the ``keep`` hypotheses with the most patches within ``threshold_px`` are refined (Levenberg-Marquardt on
   their inliers);
4. each refined pose is scored by the plan: for every patch, the largest ``plan[p, j] * exp(-e^2 / 2 sigma^2)``
   over its ``score_top`` heaviest superpoints j, where e is the reprojection error of superpoint j under the
   pose (0 behind the camera); summed over the patches. A pose that many patches' soft rows agree with wins,
   even where each agreeing superpoint was not that patch's single best;
5. the winner is re-associated with the plan and refined again (``polish_rounds`` times): each patch takes the
   candidate that best supports the pose, those within the threshold go to Levenberg-Marquardt.

Pure NumPy + OpenCV; deterministic for a given seed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

PLAN_PNP_DEFAULTS = {"hypotheses": 5000, "keep": 300, "per_row": 2, "score_top": 8, "sigma_frac": 0.5,
                     "polish_rounds": 2, "min_inliers": 6}


@dataclass
class PlanPose:
    """The verified pose and what supports it."""

    transformation: F64 | None        # (4, 4) T_cloud_to_camera, None: no hypothesis with min_inliers
    correspondences: F64              # (K, 3) [patch, superpoint, mass]: one per patch, the pose's association
    score: float                      # the plan's support of the pose (0 without one)
    num_hypotheses: int               # poses solved
    refined: F64 | None = None        # (keep, 4, 4) the refined hypotheses that were scored
    refined_scores: F64 | None = None  # (keep,) their plan support


def heaviest(plan: NDArray[np.floating], n: int) -> tuple[NDArray[np.int64], F64]:
    """Every patch's ``n`` heaviest superpoints (at most M), heaviest first -> indices (P, n), masses (P, n).
    A stable sort, so the first k columns are the same for any n >= k."""
    n = max(1, min(int(n), plan.shape[1]))
    j = np.argsort(-plan, axis=1, kind="stable")[:, :n]
    return j, np.take_along_axis(np.asarray(plan, np.float64), j, axis=1)


def _rows(j: NDArray[np.int64], mass: F64) -> F64:
    """(P, n) indices and masses -> (P * n, 3) [patch, superpoint, mass], patch-major."""
    i = np.repeat(np.arange(j.shape[0]), j.shape[1])
    return np.stack([i, j.ravel(), mass.ravel()], axis=1).astype(np.float64)


def candidates(plan: NDArray[np.floating], per_row: int) -> F64:
    """Every patch's ``per_row`` heaviest superpoints -> (P * per_row, 3) [patch, superpoint, mass]."""
    return _rows(*heaviest(plan, per_row))


def draw_triples(patch: NDArray[np.int64], weight: F64, n: int, rng: np.random.Generator) -> NDArray[np.int64]:
    """``n`` triples of candidate indices drawn in proportion to ``weight``, three different patches each
    (fewer when draws collide) -> (n', 3)."""
    w = np.maximum(np.asarray(weight, np.float64), 0.0)
    if len(w) < 3 or len(np.unique(patch)) < 3:
        return np.zeros((0, 3), np.int64)
    p = w / w.sum() if w.sum() > 0 else np.full(len(w), 1.0 / len(w))
    t = rng.choice(len(w), size=(int(n) * 2, 3), p=p)                     # with replacement; drop collisions
    pa = patch[t]
    ok = (pa[:, 0] != pa[:, 1]) & (pa[:, 0] != pa[:, 2]) & (pa[:, 1] != pa[:, 2])
    return t[ok][: int(n)]


def p3p_poses(obj: F64, img: F64, kk: F64, triples: NDArray[np.int64], cv2: Any) -> tuple[F64, F64]:
    """AP3P on each triple -> rotations (H, 3, 3), translations (H, 3) (every real solution)."""
    rs: list[F64] = []
    ts: list[F64] = []
    for tri in triples:
        try:
            _, rvecs, tvecs = cv2.solveP3P(obj[tri].reshape(-1, 1, 3), img[tri].reshape(-1, 1, 2), kk, None,
                                           flags=cv2.SOLVEPNP_AP3P)
        except cv2.error:
            continue
        for rv, tv in zip(rvecs, tvecs):
            rs.append(cv2.Rodrigues(rv)[0])
            ts.append(np.asarray(tv, np.float64).ravel())
    if not rs:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    r, t = np.asarray(rs), np.asarray(ts)
    ok = np.isfinite(r).all((1, 2)) & np.isfinite(t).all(1)
    return r[ok], t[ok]


def project_many(rs: F64, ts: F64, points: F64, kk: F64, min_z: float = 1e-3) -> tuple[F64, F64, F64]:
    """Points (n, 3) under H poses -> u, v, z, each (H, n); u, v are +inf where z <= min_z."""
    h = len(rs)
    q = (rs.reshape(3 * h, 3) @ points.T).reshape(h, 3, len(points)) + ts[:, :, None]   # one GEMM for all poses
    z = q[:, 2]
    front = z > min_z
    zz = np.where(front, z, 1.0)
    u = np.where(front, kk[0, 0] * q[:, 0] / zz + kk[0, 2], np.inf)
    v = np.where(front, kk[1, 1] * q[:, 1] / zz + kk[1, 2], np.inf)
    return u, v, z


def reprojection_many(rs: F64, ts: F64, points: F64, pixels: F64, kk: F64) -> F64:
    """Errors (H, n) of n point / pixel pairs under H poses (inf behind the camera)."""
    u, v, _ = project_many(rs, ts, points, kk)
    with np.errstate(invalid="ignore"):
        e = np.hypot(u - pixels[None, :, 0], v - pixels[None, :, 1])
    return np.where(np.isfinite(e), e, np.inf)


def inlier_mask(rs: F64, ts: F64, points: F64, pixels: F64, kk: F64, threshold_px: float,
                min_z: float = 1e-3) -> NDArray[np.bool_]:
    """Reprojection error < threshold_px for n pairs under H poses -> (H, n), without a division: float32,
    |f x + (c - u) z| tested against threshold * z (the counting step's cost is this, for ~10^4 poses)."""
    h = len(rs)
    q = (rs.reshape(3 * h, 3).astype(np.float32) @ points.T.astype(np.float32)).reshape(h, 3, len(points))
    q += ts.astype(np.float32)[:, :, None]
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    a = np.float32(kk[0, 0]) * x + (np.float32(kk[0, 2]) - pixels[:, 0].astype(np.float32))[None] * z
    b = np.float32(kk[1, 1]) * y + (np.float32(kk[1, 2]) - pixels[:, 1].astype(np.float32))[None] * z
    return (a * a + b * b < np.float32(threshold_px) ** 2 * z * z) & (z > min_z)


def plan_support(rs: F64, ts: F64, heavy: tuple[NDArray[np.int64], F64], pixels: F64, points: F64, kk: F64,
                 sigma: float, chunk: int = 64) -> tuple[F64, NDArray[np.int64]]:
    """The plan's support of each pose -> scores (H,) and each pose's best superpoint per patch (H, P).

    heavy: ``heaviest(plan, top)``, each patch's top heaviest superpoints j and their masses.
    score = sum over patches p of max over those j of plan[p, j] * exp(-e_pj^2 / (2 sigma^2)), e_pj the pixel
    distance between superpoint j's projection and patch p's centre."""
    tj, tm = heavy
    scores = np.zeros(len(rs))
    best = np.zeros((len(rs), tj.shape[0]), np.int64)
    for c0 in range(0, len(rs), chunk):
        u, v, _ = project_many(rs[c0:c0 + chunk], ts[c0:c0 + chunk], points, kk)
        du = u[:, tj] - pixels[None, :, 0, None]                         # (h, P, top)
        dv = v[:, tj] - pixels[None, :, 1, None]
        with np.errstate(invalid="ignore"):
            k = np.exp(-(du * du + dv * dv) / (2.0 * sigma * sigma))
        w = np.where(np.isfinite(k), k, 0.0) * tm[None]
        a = w.argmax(2)
        scores[c0:c0 + chunk] = np.take_along_axis(w, a[..., None], 2)[..., 0].sum(1)
        best[c0:c0 + chunk] = np.take_along_axis(np.broadcast_to(tj, w.shape), a[..., None], 2)[..., 0]
    return scores, best


def _refine(r: F64, t: F64, obj: F64, img: F64, kk: F64, cv2: Any) -> tuple[F64, F64]:
    """Levenberg-Marquardt from (r, t) on the given pairs (returned unchanged when OpenCV refuses)."""
    rv = cv2.Rodrigues(r)[0]
    tv = t.reshape(3, 1).copy()
    try:
        rv, tv = cv2.solvePnPRefineLM(obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), kk, None, rv, tv)
    except cv2.error:
        return r, t
    r2, t2 = cv2.Rodrigues(rv)[0], np.asarray(tv, np.float64).ravel()
    return (r2, t2) if np.isfinite(r2).all() and np.isfinite(t2).all() else (r, t)


def plan_pnp(plan: NDArray[np.floating], pixels: F64, points: F64, kk: F64, threshold_px: float, seed: int,
             cv2: Any, hypotheses: int = 5000, keep: int = 300, per_row: int = 2, score_top: int = 8,
             sigma_frac: float = 0.5, polish_rounds: int = 2, min_inliers: int = 6) -> PlanPose:
    """Pose of the cloud in the camera from plan (P, M), patch centres (P, 2) and superpoints (M, 3)."""
    plan = np.asarray(plan, np.float64)
    rng = np.random.default_rng([int(seed) % (2 ** 32), 7])
    tj, tm = heaviest(plan, max(int(per_row), int(score_top)))          # one stable sort for both uses
    n_row, n_top = (max(1, min(int(x), tj.shape[1])) for x in (per_row, score_top))
    cand = _rows(tj[:, :n_row], tm[:, :n_row])
    heavy = (tj[:, :n_top], tm[:, :n_top])
    ci, cj = cand[:, 0].astype(np.int64), cand[:, 1].astype(np.int64)
    obj, img = points[cj], pixels[ci]
    rs, ts = p3p_poses(obj, img, kk, draw_triples(ci, cand[:, 2], hypotheses, rng), cv2)
    n_hyp = len(rs)
    none = PlanPose(None, np.zeros((0, 3)), 0.0, n_hyp)
    if n_hyp == 0:
        return none
    inl = inlier_mask(rs, ts, obj, img, kk, threshold_px)
    counts = inl.reshape(n_hyp, plan.shape[0], -1).any(2).sum(1)          # patches with an inlier candidate
    order = np.argsort(-counts, kind="stable")[: int(keep)]
    order = order[counts[order] >= min_inliers]
    if len(order) == 0:
        return none
    rs, ts, inl = rs[order].copy(), ts[order].copy(), inl[order]
    for h in range(len(rs)):
        rs[h], ts[h] = _refine(rs[h], ts[h], obj[inl[h]], img[inl[h]], kk, cv2)
    sigma = max(1e-6, float(sigma_frac) * float(threshold_px))
    scores, _ = plan_support(rs, ts, heavy, pixels, points, kk, sigma)
    refined = np.tile(np.eye(4), (len(rs), 1, 1))
    refined[:, :3, :3], refined[:, :3, 3] = rs, ts
    b = int(np.argmax(scores))
    r, t = rs[b], ts[b]
    assoc = np.zeros(plan.shape[0], np.int64)
    for _ in range(max(0, int(polish_rounds)) + 1):
        _, best = plan_support(r[None], t[None], heavy, pixels, points, kk, sigma)
        assoc = best[0]
        e = reprojection_many(r[None], t[None], points[assoc], pixels, kk)[0]
        ok = e < threshold_px
        if ok.sum() < min_inliers:
            break
        r, t = _refine(r, t, points[assoc[ok]], pixels[ok], kk, cv2)
    score = float(plan_support(r[None], t[None], heavy, pixels, points, kk, sigma)[0][0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = r, t
    corr = np.stack([np.arange(plan.shape[0]), assoc, plan[np.arange(plan.shape[0]), assoc]], 1).astype(np.float64)
    return PlanPose(T, corr, score, n_hyp, refined, scores)
