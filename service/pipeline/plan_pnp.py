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

# hypotheses / keep: 10,000 / 600 since the photometric choice (choose_and_refine) picks among the kept ones: more
# of them are right (60 development views: one of the 300 best of 5,000 right for 20, of the 600 of 10,000 for 25)
PLAN_PNP_DEFAULTS = {"hypotheses": 10000, "keep": 600, "per_row": 2, "score_top": 8, "sigma_frac": 0.5,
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


def _pmul(a: F64, b: F64) -> F64:
    """Batched polynomial product, lowest degree first: (N, i), (N, j) -> (N, i + j - 1)."""
    out = np.zeros((a.shape[0], a.shape[1] + b.shape[1] - 1))
    for i in range(a.shape[1]):
        out[:, i:i + b.shape[1]] += a[:, i:i + 1] * b
    return out


def quartic_roots(poly: F64) -> NDArray[np.complex128]:
    """Quartics (N, 5), lowest degree first, poly[:, 4] != 0 -> their complex roots (N, 4), by Ferrari's method
    (depressed quartic, Cardano on the resolvent cubic, the resolvent root farthest from p / 2). Batched closed
    form: 3x faster than the companion matrices' eigenvalues, as accurate on random real-rooted quartics."""
    a4 = poly[:, 4]
    b, c, d, e = (poly[:, 3] / a4, poly[:, 2] / a4, poly[:, 1] / a4, poly[:, 0] / a4)
    b2 = b * b
    p = c - 3 * b2 / 8
    q = d - b * c / 2 + b2 * b / 8
    r = e - b * d / 4 + b2 * c / 16 - 3 * b2 * b2 / 256
    # resolvent z^3 + A z^2 + B z + C, A = -p/2, B = -r, C = (4 p r - q^2) / 8
    A, B, C = -p / 2, -r, (4 * p * r - q * q) / 8
    P = B - A * A / 3
    Q = 2 * A ** 3 / 27 - A * B / 3 + C
    sq = np.sqrt((Q * Q / 4 + P ** 3 / 27).astype(np.complex128))
    w1, w2 = -Q / 2 + sq, -Q / 2 - sq
    w = np.where(np.abs(w1) >= np.abs(w2), w1, w2)
    u = w ** (1.0 / 3.0)
    om = np.exp(2j * np.pi / 3 * np.arange(3))
    uk = u[:, None] * om[None]
    safe = np.abs(uk) > 1e-300
    t = np.where(safe, uk - P[:, None] / (3 * np.where(safe, uk, 1)), 0)
    z = t - A[:, None] / 3                                              # (N, 3)
    k = np.argmax(np.abs(2 * z - p[:, None]), axis=1)
    z = z[np.arange(len(z)), k]
    s = np.sqrt(2 * z - p)
    s_safe = np.where(np.abs(s) > 1e-300, s, 1)
    h = q / (2 * s_safe)
    d1 = np.sqrt(s * s - 4 * (z + h))
    d2 = np.sqrt(s * s - 4 * (z - h))
    y = np.stack([(s + d1) / 2, (s - d1) / 2, (-s + d2) / 2, (-s - d2) / 2], 1)
    return y - b[:, None] / 4


def _frame(p: F64) -> tuple[F64, NDArray[np.bool_]]:
    """Three points per row (H, 3, 3) -> the orthonormal frame they span (columns: along p1 - p0, then p2 - p0
    made orthogonal, then their cross product) and whether they span one (not collinear)."""
    e1 = p[:, 1] - p[:, 0]
    n1 = np.linalg.norm(e1, axis=1)
    e1 = e1 / np.maximum(n1, 1e-300)[:, None]
    x = p[:, 2] - p[:, 0]
    e2 = x - (x * e1).sum(1)[:, None] * e1
    n2 = np.linalg.norm(e2, axis=1)
    e2 = e2 / np.maximum(n2, 1e-300)[:, None]
    scale = np.maximum(1e-12, np.abs(p).max((1, 2)))
    return np.stack([e1, e2, np.cross(e1, e2)], 2), (n1 > 1e-9 * scale) & (n2 > 1e-9 * scale)


def p3p_many(world: F64, rays: F64, imag_tol: float = 1e-6) -> tuple[F64, F64, NDArray[np.int64]]:
    """Grunert's P3P for N triples at once: world points (N, 3, 3) and their unit camera rays (N, 3, 3) ->
    rotations (H, 3, 3), translations (H, 3) and the triple each came from (H,): every real solution with the
    three points in front of the camera (up to four per triple).

    With s_i the distances along the rays, s2 = u s1, s3 = v s1; the law of cosines on the three sides gives u
    linear in v and a quartic in v, which is built here by polynomial products and solved by Ferrari's method
    (``quartic_roots``), then polished by two Newton steps. The pose maps the frame of the world
    triple onto that of the camera triple (exact for an exact solution). Replaces a Python loop over OpenCV's
    AP3P (5,000 calls: 0.3 s of the route's pose stage; this is ~0.02 s), with the same solutions: on 5,000 noisy
    random triples the solution nearest the truth had the same error distribution."""
    p1, p2, p3 = world[:, 0], world[:, 1], world[:, 2]
    j1, j2, j3 = rays[:, 0], rays[:, 1], rays[:, 2]
    a2, b2, c2 = (((x - y) ** 2).sum(1) for x, y in ((p2, p3), (p1, p3), (p1, p2)))
    ca, cb, cg = ((x * y).sum(1) for x, y in ((j2, j3), (j1, j3), (j1, j2)))
    ok = b2 > 1e-12 * np.maximum(a2, c2)
    bb = np.where(ok, b2, 1.0)
    k, cc = (a2 - c2) / bb, c2 / bb
    one = np.ones_like(k)
    num = np.stack([1 + k, -2 * k * cb, k - 1], 1)                        # u = num(v) / den(v)
    den = np.stack([2 * cg, -2 * ca], 1)
    q = np.stack([one, -2 * cb, one], 1)                                  # b^2 / s1^2 = q(v)
    dd = _pmul(den, den)
    pad = np.zeros((len(k), 2))
    # c^2 / s1^2 = 1 + u^2 - 2 u cos(gamma) = (c^2 / b^2) q(v), times den(v)^2:
    poly = np.concatenate([dd, pad], 1) + _pmul(num, num) - 2 * cg[:, None] * np.concatenate(
        [_pmul(num, den), pad[:, :1]], 1) - cc[:, None] * _pmul(q, dd)
    lead = poly[:, 4]
    ok &= np.abs(lead) > 1e-12 * np.abs(poly).max(1)
    with np.errstate(all="ignore"):
        roots = quartic_roots(np.where(ok[:, None], poly, np.array([0.0, 0.0, 0.0, 0.0, 1.0])))
    real = np.abs(roots.imag) < imag_tol * np.maximum(1.0, np.abs(roots.real))
    v = roots.real
    for _ in range(2):                                                    # Newton on the quartic
        f = poly[:, 4, None]
        fp = np.zeros_like(v)
        for c in range(3, -1, -1):
            fp = fp * v + f
            f = f * v + poly[:, c, None]
        v = np.where(np.abs(fp) > 1e-300, v - f / np.where(np.abs(fp) > 1e-300, fp, 1.0), v)
    dv = den[:, :1] + den[:, 1:] * v
    safe = np.abs(dv) > 1e-12
    u = (num[:, :1] + num[:, 1:2] * v + num[:, 2:] * v * v) / np.where(safe, dv, 1.0)
    qv = q[:, :1] + q[:, 1:2] * v + v * v
    good = real & ok[:, None] & safe & (v > 0) & (u > 0) & (qv > 1e-12)
    src, col = np.nonzero(good)
    s1 = np.sqrt(b2[src] / qv[src, col])
    cam = rays[src] * np.stack([s1, u[src, col] * s1, v[src, col] * s1], 1)[:, :, None]
    fw, okw = _frame(world[src])
    fc, okc = _frame(cam)
    r = np.einsum("hij,hkj->hik", fc, fw)
    t = cam[:, 0] - np.einsum("hij,hj->hi", r, world[src][:, 0])
    keep = okw & okc & np.isfinite(r).all((1, 2)) & np.isfinite(t).all(1)
    return r[keep], t[keep], src[keep]


def p3p_poses(obj: F64, img: F64, kk: F64, triples: NDArray[np.int64]) -> tuple[F64, F64]:
    """P3P on each triple of (obj, img) pairs -> rotations (H, 3, 3), translations (H, 3) (every real solution)."""
    if len(triples) == 0:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    ray = np.concatenate([(img - kk[:2, 2]) / np.array([kk[0, 0], kk[1, 1]]), np.ones((len(img), 1))], 1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    r, t, _ = p3p_many(obj[triples], ray[triples])
    return r, t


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


def _patch_hits(mask: NDArray[np.bool_], per_row: int) -> NDArray[np.int64]:
    """Inlier masks (H, P * per_row) over patch-major candidates -> patches with an inlier candidate (H,)."""
    hit = mask[:, 0::per_row]
    for k in range(1, per_row):
        hit = hit | mask[:, k::per_row]
    return hit.sum(1)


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


def associate(plan: NDArray[np.floating], transformation: F64, pixels: F64, points: F64, kk: F64,
              threshold_px: float, score_top: int = 8, sigma_frac: float = 0.5) -> F64:
    """The plan's correspondences under a given pose -> (P, 3) [patch, superpoint, mass]: each patch takes the
    one of its ``score_top`` heaviest superpoints that best supports the pose (what plan_pnp's winner gets)."""
    plan = np.asarray(plan, np.float64)
    heavy = heaviest(plan, score_top)
    sigma = max(1e-6, float(sigma_frac) * float(threshold_px))
    _, best = plan_support(transformation[None, :3, :3], transformation[None, :3, 3], heavy, pixels, points, kk, sigma)
    rows = np.arange(plan.shape[0])
    return np.stack([rows, best[0], plan[rows, best[0]]], 1).astype(np.float64)


def _so3_exp(w: F64) -> F64:
    """Rotation vectors (H, 3) -> rotation matrices (H, 3, 3) (Rodrigues)."""
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-12
    k = w / np.where(small, 1.0, th)[:, None]
    kx = np.zeros((len(w), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx -= kx.transpose(0, 2, 1)
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3)[None] + s * kx + (1.0 - c) * (kx @ kx)


def refine_many(rs: F64, ts: F64, obj: F64, img: F64, kk: F64, masks: NDArray[np.bool_], iterations: int = 20,
                min_z: float = 1e-6, group: int = 128) -> tuple[F64, F64]:
    """``_refine_batch`` over groups of ``group`` poses of similar inlier counts (sorted by count): each group is
    padded only to its own largest count, and its arrays stay in cache (one batch padded to the largest count
    did 1.5-2x the work needed on development views). 0: one batch. A group stops on its own when none of its
    poses can improve, so a pose's result can differ from the one-batch run by the last damped steps (below
    1e-8 on 8 benchmark views, where the route's answers moved by 4e-8 at most)."""
    masks = np.asarray(masks, bool)
    if group <= 0 or len(masks) <= group:
        return _refine_batch(rs, ts, obj, img, kk, masks, iterations, min_z)
    r_out, t_out = np.array(rs, np.float64), np.array(ts, np.float64)
    order = np.argsort(masks.sum(1), kind="stable")
    for g0 in range(0, len(order), int(group)):
        sel = order[g0:g0 + int(group)]
        r_out[sel], t_out[sel] = _refine_batch(r_out[sel], t_out[sel], obj, img, kk, masks[sel], iterations, min_z)
    return r_out, t_out


def _refine_batch(rs: F64, ts: F64, obj: F64, img: F64, kk: F64, masks: NDArray[np.bool_], iterations: int = 20,
                  min_z: float = 1e-6) -> tuple[F64, F64]:
    """Levenberg-Marquardt on the reprojection error for H poses at once, pose h on the pairs masks[h] (H, n)
    -> refined rotations (H, 3, 3) and translations (H, 3). The step is a left perturbation of the camera-frame
    points (q -> q + w x q + d), with Marquardt's damping of the diagonal; a step is taken only where it lowers
    that pose's squared error. Pairs behind the camera weigh nothing. What OpenCV's solvePnPRefineLM does for one
    pose, for all the kept hypotheses in a few batched products over each pose's own pairs (gathered, padded)."""
    fx, fy, cx, cy = kk[0, 0], kk[1, 1], kk[0, 2], kk[1, 2]
    masks = np.asarray(masks, bool)
    m = max(1, int(masks.sum(1).max())) if len(masks) else 1
    idx = np.argsort(~masks, axis=1, kind="stable")[:, :m]                 # each pose's pairs first
    w0 = np.take_along_axis(masks, idx, 1).astype(np.float64)
    ob, im = obj[idx], img[idx]                                           # (H, m, 3), (H, m, 2)
    obx, oby, obz = (np.ascontiguousarray(ob[..., i]) for i in range(3))  # planar: (H, m) each
    imu, imv = np.ascontiguousarray(im[..., 0]), np.ascontiguousarray(im[..., 1])
    r, t = np.array(rs, np.float64), np.array(ts, np.float64)

    def residuals(r: F64, t: F64) -> tuple[F64, ...]:
        qx, qy, z = (r[:, i, 0, None] * obx + r[:, i, 1, None] * oby + r[:, i, 2, None] * obz + t[:, i, None]
                     for i in range(3))
        front = z > min_z
        iz = np.where(front, 1.0 / np.where(front, z, 1.0), 0.0)
        w = w0 * front
        xi, yi = qx * iz, qy * iz
        ru = (fx * xi + cx - imu) * w
        rv = (fy * yi + cy - imv) * w
        return (ru * ru + rv * rv).sum(1), ru, rv, xi, yi, iz, w

    cost, ru, rv, xi, yi, iz, w = residuals(r, t)
    lam = np.full(len(r), 1e-3)
    eye6 = np.eye(6)[None]
    jt = np.zeros(r.shape[:1] + (6, 2 * m))                               # J^T, rows contiguous: u pairs, v pairs
    for _ in range(int(iterations)):
        zz = w * iz
        xw, yw, xyw = xi * w, yi * w, xi * yi * w
        ju, jv = jt[:, :, :m], jt[:, :, m:]
        np.multiply(xyw, -fx, out=ju[:, 0])
        np.multiply(xi * xw + w, fx, out=ju[:, 1])
        np.multiply(yw, -fx, out=ju[:, 2])
        np.multiply(zz, fx, out=ju[:, 3])
        np.multiply(xi * zz, -fx, out=ju[:, 5])
        np.multiply(yi * yw + w, -fy, out=jv[:, 0])
        np.multiply(xyw, fy, out=jv[:, 1])
        np.multiply(xw, fy, out=jv[:, 2])
        np.multiply(zz, fy, out=jv[:, 4])
        np.multiply(yi * zz, -fy, out=jv[:, 5])
        j = jt.transpose(0, 2, 1)
        a = jt @ j                                                        # (H, 6, 6)
        g = (jt @ np.concatenate([ru, rv], 1)[..., None])[..., 0]
        diag = np.maximum(np.einsum("hii->hi", a), 1e-9)
        step = -np.linalg.solve(a + lam[:, None, None] * diag[:, :, None] * eye6, g[..., None])[..., 0]
        step = np.where(np.isfinite(step), step, 0.0)
        dr = _so3_exp(step[:, :3])
        r2 = dr @ r
        t2 = (dr @ t[..., None])[..., 0] + step[:, 3:]
        new = residuals(r2, t2)
        better = new[0] < cost
        lam = np.clip(np.where(better, lam * 0.1, lam * 10.0), 1e-9, 1e9)
        if not better.any():
            if (lam >= 1e6).all():
                break
            continue
        b = better[:, None]
        r, t = np.where(b[..., None], r2, r), np.where(b, t2, t)
        cost = np.where(better, new[0], cost)
        ru, rv, xi, yi, iz, w = (np.where(b, x_new, x_old) for x_new, x_old in zip(new[1:], (ru, rv, xi, yi, iz, w)))
    return r, t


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


@dataclass
class CountedHypotheses:
    """plan_pnp's first steps: the P3P hypotheses and how many patches each explains."""

    rs: F64                           # (H, 3, 3) rotations
    ts: F64                           # (H, 3) translations
    counts: NDArray[np.int64]         # (H,) patches with a candidate within the threshold
    obj: F64                          # (P * per_row, 3) the candidates' superpoints
    img: F64                          # (P * per_row, 2) and their patches' pixels
    heavy: tuple[NDArray[np.int64], F64]   # every patch's score_top heaviest superpoints and masses


def counted_hypotheses(plan: F64, pixels: F64, points: F64, kk: F64, threshold_px: float, seed: int,
                       hypotheses: int, per_row: int, score_top: int, chunk: int = 64) -> CountedHypotheses:
    """Candidates (every patch's ``per_row`` heaviest superpoints), ``hypotheses`` triples drawn by their mass
    (seeded by ``seed``), their P3P poses, and each pose's count (``chunk`` poses at a time)."""
    rng = np.random.default_rng([int(seed) % (2 ** 32), 7])
    tj, tm = heaviest(plan, max(int(per_row), int(score_top)))          # one stable sort for both uses
    n_row, n_top = (max(1, min(int(x), tj.shape[1])) for x in (per_row, score_top))
    cand = _rows(tj[:, :n_row], tm[:, :n_row])
    ci, cj = cand[:, 0].astype(np.int64), cand[:, 1].astype(np.int64)
    obj, img = points[cj], pixels[ci]
    rs, ts = p3p_poses(obj, img, kk, draw_triples(ci, cand[:, 2], hypotheses, rng))
    counts = (np.concatenate([_patch_hits(inlier_mask(rs[c:c + chunk], ts[c:c + chunk], obj, img, kk, threshold_px),
                                          n_row) for c in range(0, len(rs), chunk)])
              if len(rs) else np.zeros(0, np.int64))
    return CountedHypotheses(rs, ts, counts, obj, img, (tj[:, :n_top], tm[:, :n_top]))


def plan_pnp(plan: NDArray[np.floating], pixels: F64, points: F64, kk: F64, threshold_px: float, seed: int,
             cv2: Any, hypotheses: int = 5000, keep: int = 300, per_row: int = 2, score_top: int = 8,
             sigma_frac: float = 0.5, polish_rounds: int = 2, min_inliers: int = 6,
             chunk: int = 64) -> PlanPose:
    """Pose of the cloud in the camera from plan (P, M), patch centres (P, 2) and superpoints (M, 3).
    ``chunk``: poses counted at a time (64 keeps the counting step's arrays in cache: the same counts, and on 8
    benchmark views the pose stage took 0.9x its time with 512)."""
    plan = np.asarray(plan, np.float64)
    rh = counted_hypotheses(plan, pixels, points, kk, threshold_px, seed, hypotheses, per_row, score_top, chunk)
    rs, ts, counts, obj, img, heavy = rh.rs, rh.ts, rh.counts, rh.obj, rh.img, rh.heavy
    n_hyp = len(rs)
    none = PlanPose(None, np.zeros((0, 3)), 0.0, n_hyp)
    if n_hyp == 0:
        return none
    order = np.argsort(-counts, kind="stable")[: int(keep)]
    order = order[counts[order] >= min_inliers]
    if len(order) == 0:
        return none
    inl = inlier_mask(rs[order], ts[order], obj, img, kk, threshold_px)
    rs, ts = refine_many(rs[order], ts[order], obj, img, kk, inl)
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
