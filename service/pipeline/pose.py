"""Pose from the denoised matching matrix, in NumPy: correspondence extraction, weighted Procrustes (SVD),
vectorised RANSAC over coarse correspondences (as the paper does for 3DMatch), point-to-plane and
point-to-point ICP, and Open3D-style fitness / inlier RMSE.

Transforms are named ``transform_src_to_ref`` (4, 4): p_ref = R @ p_src + t.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from service.pipeline.preprocess import pca_frames

F64 = NDArray[np.float64]


def make_transform(r: F64, t: F64) -> F64:
    """(3, 3), (3,) -> (4, 4)."""
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, t
    return out


def rigid_inverse(t: F64) -> F64:
    """Inverse of a rigid (4, 4) transform: [R^T, -R^T t]."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def apply_transform(transform: F64, points: NDArray[np.floating]) -> F64:
    """(4, 4), (n, 3) -> (n, 3) float64."""
    return points.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]


def extract_correspondences(plan: NDArray[np.floating], min_confidence: float) -> NDArray[np.float64]:
    """Union of row and column maxima of the plan above min_confidence: (N, M) -> (K, 3) [src, ref, conf],
    sorted by confidence, descending (the official 3DMatch selection, ``mutual=False``)."""
    n, m = plan.shape
    j = plan.argmax(axis=1)
    i = plan.argmax(axis=0)
    rows = np.concatenate([np.arange(n), i])
    cols = np.concatenate([j, np.arange(m)])
    key = np.unique(rows.astype(np.int64) * m + cols)
    r, c = key // m, key % m
    conf = plan[r, c].astype(np.float64)
    keep = conf >= min_confidence
    r, c, conf = r[keep], c[keep], conf[keep]
    order = np.argsort(-conf, kind="stable")
    return np.stack([r[order], c[order], conf[order]], axis=1).astype(np.float64)


def weighted_procrustes(src: F64, ref: F64, w: F64 | None = None) -> F64:
    """Kabsch with weights and the reflection fix: (K, 3), (K, 3), (K,) -> transform (4, 4)."""
    w = np.ones(len(src)) if w is None else np.asarray(w, dtype=np.float64)
    w = w / max(w.sum(), 1e-12)
    mu_s, mu_r = w @ src, w @ ref
    h = (src - mu_s).T @ ((ref - mu_r) * w[:, None])                       # (3, 3)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return make_transform(r, mu_r - r @ mu_s)


DOFS = ("6", "4", "3")   # full rigid; yaw about the gravity axis + translation; translation only


def gravity_basis(gravity: F64) -> F64:
    """An orthonormal basis (3, 3) whose last row is the unit gravity axis (rows: e1, e2, g)."""
    g = np.asarray(gravity, dtype=np.float64)
    g = g / np.linalg.norm(g)
    a = np.array([1.0, 0.0, 0.0]) if abs(g[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(g, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(g, e1), g])


def constrained_procrustes(src: F64, ref: F64, w: F64 | None = None, dof: str = "6",
                           gravity: F64 | None = None) -> F64:
    """Weighted least-squares pose with ``dof`` degrees of freedom: (K, 3), (K, 3), (K,) -> (4, 4).

    "6": Kabsch. "4": rotation about the gravity axis only (roll and pitch stay exactly zero) plus
    translation, the closed form theta = atan2(sum w (a x b)_g, sum w a . b) in the plane normal to g.
    "3": translation only (R = I)."""
    if dof == "6":
        return weighted_procrustes(src, ref, w)
    w = np.ones(len(src)) if w is None else np.asarray(w, dtype=np.float64)
    w = w / max(w.sum(), 1e-12)
    mu_s, mu_r = w @ src, w @ ref
    if dof == "3":
        return make_transform(np.eye(3), mu_r - mu_s)
    b = gravity_basis(np.array([0.0, 0.0, 1.0]) if gravity is None else gravity)
    a, c = (src - mu_s) @ b.T, (ref - mu_r) @ b.T                        # coordinates (e1, e2, g)
    theta = np.arctan2(w @ (a[:, 0] * c[:, 1] - a[:, 1] * c[:, 0]), w @ (a[:, 0] * c[:, 0] + a[:, 1] * c[:, 1]))
    rz = np.array([[np.cos(theta), -np.sin(theta), 0.0], [np.sin(theta), np.cos(theta), 0.0], [0.0, 0.0, 1.0]])
    r = b.T @ rz @ b
    return make_transform(r, mu_r - r @ mu_s)


def _batched_constrained(src: F64, ref: F64, dof: str, gravity: F64 | None) -> tuple[F64, F64]:
    """As batched_kabsch for dof "4" / "3": (H, 3, 3) samples -> R (H, 3, 3), t (H, 3)."""
    if dof == "6":
        return batched_kabsch(src, ref)
    mu_s, mu_r = src.mean(1, keepdims=True), ref.mean(1, keepdims=True)
    h = len(src)
    if dof == "3":
        return np.tile(np.eye(3), (h, 1, 1)), (mu_r - mu_s)[:, 0]
    b = gravity_basis(np.array([0.0, 0.0, 1.0]) if gravity is None else gravity)
    a, c = (src - mu_s) @ b.T, (ref - mu_r) @ b.T
    theta = np.arctan2((a[..., 0] * c[..., 1] - a[..., 1] * c[..., 0]).sum(1),
                       (a[..., 0] * c[..., 0] + a[..., 1] * c[..., 1]).sum(1))
    rz = np.zeros((h, 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = (np.cos(theta), -np.sin(theta), np.sin(theta),
                                                                         np.cos(theta), 1.0)
    r = b.T[None] @ rz @ b[None]
    return r, mu_r[:, 0] - np.einsum("hij,hj->hi", r, mu_s[:, 0])


def batched_kabsch(src: F64, ref: F64, w: F64 | None = None) -> tuple[F64, F64]:
    """Kabsch (reflection-corrected) for a batch of point sets: (H, k, 3) src, ref [, (H, k) weights] ->
    R (H, 3, 3), t (H, 3) minimising sum_j w_j |R src_j + t - ref_j|^2 per set (RANSAC's minimal samples:
    unweighted; the non-rigid anchors' local motions: weighted)."""
    if w is None:
        mu_s, mu_r = src.mean(1, keepdims=True), ref.mean(1, keepdims=True)
        h = np.einsum("hki,hkj->hij", src - mu_s, ref - mu_r)
    else:
        ws = w.sum(1)[:, None, None] + 1e-12
        mu_s, mu_r = np.einsum("hk,hkd->hd", w, src)[:, None] / ws, np.einsum("hk,hkd->hd", w, ref)[:, None] / ws
        h = np.einsum("hk,hki,hkj->hij", w, src - mu_s, ref - mu_r)
    u, _, vt = np.linalg.svd(h)
    v = np.transpose(vt, (0, 2, 1))
    d = np.sign(np.linalg.det(v @ np.transpose(u, (0, 2, 1))))
    d[d == 0] = 1.0
    dm = np.tile(np.eye(3), (len(h), 1, 1))
    dm[:, 2, 2] = d
    r = v @ dm @ np.transpose(u, (0, 2, 1))
    t = mu_r[:, 0] - np.einsum("hij,hj->hi", r, mu_s[:, 0])
    return r, t


@dataclass(frozen=True)
class RansacResult:
    transform_src_to_ref: F64
    inlier_mask: NDArray[np.bool_]
    num_hypotheses: int


def _edge_consistent(src: F64, ref: F64, idx: NDArray[np.int64], ratio: float) -> NDArray[np.bool_]:
    """Open3D's CorrespondenceCheckerBasedOnEdgeLength for many 3-point samples: (H, 3) -> (H,) bool.

    A rigid motion keeps the triangle's side lengths, so samples whose sides disagree by more than the ratio
    cannot be all inliers; rejecting them costs a few flops instead of a Kabsch and a K-point scoring."""
    ok = np.ones(len(idx), dtype=bool)
    for a, b in ((0, 1), (1, 2), (0, 2)):
        ls = np.linalg.norm(src[idx[:, a]] - src[idx[:, b]], axis=1)
        lr = np.linalg.norm(ref[idx[:, a]] - ref[idx[:, b]], axis=1)
        ok &= (np.minimum(ls, lr) >= ratio * np.maximum(ls, lr)) & (ls > 1e-6)
    return ok


def ransac_rigid(src: F64, ref: F64, weights: F64, threshold: float, iterations: int,
                 rng: np.random.Generator, batch: int = 5000, edge_ratio: float = 0.9,
                 tick: Callable[[], None] | None = None, dof: str = "6", gravity: F64 | None = None,
                 accept: Callable[[F64, F64], NDArray[np.bool_]] | None = None,
                 confidence: float = 0.9999) -> RansacResult:
    """RANSAC over correspondences (3-point samples drawn with probability ~ weight, pruned by the edge-length
    check), scored by the summed weight of inliers, then inlier-reweighted Procrustes:
    (K, 3), (K, 3), (K,) -> RansacResult. ``tick()`` runs before each batch (it may raise to abort).
    ``dof`` / ``gravity`` constrain the model (see constrained_procrustes); ``accept(R, t) -> (h,) bool``
    discards hypotheses outside a prior (an initial guess's trust region).
    Stops early, as Open3D's RANSACConvergenceCriteria does, once ``done`` samples make missing a better
    model unlikely: done >= log(1 - confidence) / log(1 - w^3), w the best model's inlier share by weight."""
    k = len(src)
    if k < 3:
        return RansacResult(np.eye(4), np.zeros(k, dtype=bool), 0)
    p = weights / weights.sum()
    best_score, best_t = -1.0, np.eye(4)
    thr2 = threshold ** 2
    done = 0
    while done < iterations:
        if tick is not None:
            tick()
        h = min(batch, iterations - done)
        done += h
        idx = rng.choice(k, size=(h, 3), p=p)
        idx = idx[_edge_consistent(src, ref, idx, edge_ratio)]
        if len(idx) == 0:
            continue
        for c in range(0, len(idx), 512):                                   # bounded (512, K, 3) blocks
            r, t = _batched_constrained(src[idx[c:c + 512]], ref[idx[c:c + 512]], dof, gravity)
            res = np.einsum("hij,kj->hki", r, src) + t[:, None, :] - ref[None]   # (h, K, 3)
            score = ((res ** 2).sum(-1) < thr2).astype(np.float64) @ weights      # (h,)
            if accept is not None:
                score[~accept(r, t)] = -1.0
            b = int(np.argmax(score))
            if score[b] > best_score:
                best_score, best_t = float(score[b]), make_transform(r[b], t[b])
        w_in = min(max(best_score, 0.0) / max(float(weights.sum()), 1e-12), 1.0 - 1e-9)
        if w_in > 0 and done >= np.log(1.0 - confidence) / np.log(1.0 - w_in ** 3):
            break
    transform = best_t
    for _ in range(3):                                                     # refine on the inliers
        res = ((apply_transform(transform, src) - ref) ** 2).sum(1)
        mask = res < thr2
        if mask.sum() < 3:
            break
        transform = constrained_procrustes(src[mask], ref[mask], weights[mask], dof, gravity)
    mask = ((apply_transform(transform, src) - ref) ** 2).sum(1) < thr2
    return RansacResult(transform, mask, iterations)


def icp_point_to_point(src: F64, ref_tree: cKDTree, ref: F64, init: F64, max_distance: float,
                       iterations: int, dof: str = "6", gravity: F64 | None = None, workers: int = 1) -> F64:
    """Point-to-point ICP from init: src (n, 3), ref (m, 3) with its tree -> refined transform (4, 4).
    With dof "4" / "3" every step keeps the constraint, so the result does too (given a constrained init).
    ``workers``: threads for the nearest-neighbour queries (the answer does not depend on it)."""
    transform = init.copy()
    for _ in range(iterations):
        moved = apply_transform(transform, src)
        d, j = ref_tree.query(moved, k=1, distance_upper_bound=max_distance, workers=workers)
        ok = np.isfinite(d)
        if ok.sum() < 10:
            break
        step = constrained_procrustes(moved[ok], ref[j[ok]], None, dof, gravity)
        transform = step @ transform
        if np.linalg.norm(step[:3, 3]) < 1e-5 and np.abs(step[:3, :3] - np.eye(3)).max() < 1e-6:
            break
    return transform


ICP_METHODS = ("point_to_plane", "point_to_point")
DEFAULT_ICP_METHOD = "point_to_plane"   # a manifest's pose.icp_method overrides it (models 0.2.0 and older have none)


def icp_method(pose_cfg: dict) -> str:
    """The refinement a model's pose config asks for (DEFAULT_ICP_METHOD when it names none)."""
    return str(pose_cfg.get("icp_method", DEFAULT_ICP_METHOD))


def rotvec_to_matrix(w: F64) -> F64:
    """Rodrigues: rotation vector (3,) (axis * angle, radians) -> rotation matrix (3, 3)."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = np.asarray(w, np.float64) / th
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(th) * kx + (1.0 - np.cos(th)) * kx @ kx


class _LazyNormals:
    """PCA normals of target points (``k`` neighbours; sign arbitrary), computed once each, only when a target
    point is first matched."""

    def __init__(self, tree: cKDTree, ref: F64, k: int, workers: int) -> None:
        self.tree, self.ref, self.workers = tree, ref, workers
        self.k = min(int(k), len(ref))
        self.normals = np.zeros((len(ref), 3))
        self.have = np.zeros(len(ref), dtype=bool)

    def __call__(self, jj: NDArray[np.int64]) -> F64:
        need = np.unique(jj[~self.have[jj]])
        if len(need):
            _, nb = self.tree.query(self.ref[need], k=self.k, workers=self.workers)
            self.normals[need] = pca_frames(self.ref[nb])[0]
            self.have[need] = True
        return self.normals[jj]


def _plane_pairs(moved: F64, ref_tree: cKDTree, ref: F64, normals: _LazyNormals, max_distance: float,
                 workers: int) -> tuple[F64, F64, F64] | None:
    """Each moved source point's nearest target point within ``max_distance`` -> (source points, their
    targets, the targets' normals), or None with fewer than 10 pairs (or too few target points for normals)."""
    d, j = ref_tree.query(moved, k=1, distance_upper_bound=max_distance, workers=workers)
    ok = np.isfinite(d)
    if ok.sum() < 10 or normals.k < 3:
        return None
    jj = j[ok]
    return moved[ok], ref[jj], normals(jj)


def _damped_step(a: F64, r: F64) -> F64:
    """Gauss-Newton step of the linearised residuals r + a x: the normal equations with a small ridge term, so a
    direction the pairs do not constrain is damped, not moved."""
    h = a.T @ a
    return np.linalg.solve(h + (1e-6 * np.trace(h) / a.shape[1] + 1e-12) * np.eye(a.shape[1]), -a.T @ r)


def icp_point_to_plane(src: F64, ref_tree: cKDTree, ref: F64, init: F64, max_distance: float, iterations: int,
                       normal_k: int = 10, workers: int = 1, tolerance: float = 0.0) -> F64:
    """Point-to-plane ICP from init (Chen & Medioni; what Open3D's TransformationEstimationPointToPlane does):
    each step minimises sum ((R p + t - q) . n_q)^2 over the pairs (p, nearest q within max_distance), linearised
    in the rotation vector, then applied exactly (Rodrigues). src (n, 3), ref (m, 3) with its tree -> (4, 4).

    It slides along surfaces, so it converges in a few steps where point-to-point needs many and lands
    at the surfaces' sub-voxel alignment (point-to-point stops at the grid's quantisation). The target normals
    (PCA of ``normal_k`` neighbours; their sign does not matter) are computed only for target points that
    are some source point's match. A direction the pairs do not constrain (one plane: sliding along it) is
    damped, not moved: the normal equations carry a small ridge term.
    ``tolerance`` (m, 0 = off): stop once a step moves no source point by more than it (bounded by
    |t| + |w| max |p|); without it the loop runs until the step is below 1 um / 0.1 urad or ``iterations``, which on
    real scans takes 2x the steps for changes under 0.01 deg (some pairs end in a 2-cycle of two nearest-point
    sets and use every iteration)."""
    transform = init.copy()
    normals = _LazyNormals(ref_tree, ref, normal_k, workers)
    for _ in range(iterations):
        pairs = _plane_pairs(apply_transform(transform, src), ref_tree, ref, normals, max_distance, workers)
        if pairs is None:
            break
        p, q, n = pairs
        x = _damped_step(np.concatenate([np.cross(p, n), n], axis=1), ((p - q) * n).sum(1))   # d r / d (w, t)
        transform = make_transform(rotvec_to_matrix(x[:3]), x[3:]) @ transform
        if np.linalg.norm(x[3:]) < 1e-6 and np.linalg.norm(x[:3]) < 1e-7:
            break
        if tolerance > 0 and (np.linalg.norm(x[3:]) + np.linalg.norm(x[:3]) * np.sqrt((p * p).sum(1).max())
                              < tolerance):
            break
    return transform


def refine_icp(src: F64, ref_tree: cKDTree, ref: F64, init: F64, max_distance: float, iterations: int,
               dof: str = "6", gravity: F64 | None = None, method: str = DEFAULT_ICP_METHOD, workers: int = 1,
               tolerance: float = 0.0) -> F64:
    """The refinement stage: point-to-plane ICP for a free pose (stopping at ``tolerance``, see
    icp_point_to_plane); point-to-point (whose every step keeps the constraint) for dof "4" / "3" or when
    ``method`` asks for it."""
    if method == "point_to_plane" and dof == "6":
        return icp_point_to_plane(src, ref_tree, ref, init, max_distance, iterations, workers=workers,
                                  tolerance=tolerance)
    if method not in ICP_METHODS:
        raise ValueError(f"unknown ICP method {method!r}")
    return icp_point_to_point(src, ref_tree, ref, init, max_distance, iterations, dof, gravity, workers)


def scale_icp(src: F64, ref_tree: cKDTree, ref: F64, init: F64, max_distance: float, iterations: int,
              scale_range: tuple[float, float] = (0.5, 2.0), normal_k: int = 10, workers: int = 1
              ) -> tuple[float, F64]:
    """Point-to-plane ICP with a scale (7 degrees of freedom) for a source whose metric scale is only
    approximate (a monocular depth cloud): -> (s, transform (4, 4)) with ref ~ transform(s * src).

    Each step minimises sum ((m' - q) . n_q)^2 over the pairs (m = the moved source point, nearest q within
    ``max_distance``), m' = e^ds R_w (m - mu) + mu + dt about the pairs' centroid mu, linearised in (w, dt, ds):
    the Jacobian row of a pair is [(m - mu) x n, n, n . (m - mu)]. Unconstrained directions are damped by a
    small ridge term, as in ``icp_point_to_plane``; s stays inside ``scale_range``.

    Why point-to-plane, not a least-squares similarity of point pairs (Umeyama inside ICP): with partial
    overlap the point-pair optimum shrinks the source towards the dense part of the target (measured on 12
    lifted views with 8 % too-small depth: s = 0.74 and a 1 m error); along the normals, a shrunk source
    pays wherever two parallel surfaces (floor and table top, facing walls) are both seen."""
    s, r_t, t_t = 1.0, init[:3, :3].copy(), init[:3, 3].copy()
    normals = _LazyNormals(ref_tree, ref, normal_k, workers)
    for _ in range(iterations):
        pairs = _plane_pairs((s * src) @ r_t.T + t_t, ref_tree, ref, normals, max_distance, workers)
        if pairs is None:
            break
        m, q, n = pairs
        mu = m.mean(0)
        mc = m - mu
        x = _damped_step(np.concatenate([np.cross(mc, n), n, (n * mc).sum(1, keepdims=True)], axis=1),
                         ((m - q) * n).sum(1))
        rw, e = rotvec_to_matrix(x[:3]), float(np.exp(x[6]))
        e = float(np.clip(s * e, *scale_range)) / s
        s, r_t, t_t = s * e, rw @ r_t, e * rw @ (t_t - mu) + mu + x[3:6]
        if np.linalg.norm(x[3:6]) < 1e-6 and np.linalg.norm(x[:3]) < 1e-7 and abs(x[6]) < 1e-7:
            break
    return s, make_transform(r_t, t_t)


def fitness_rmse(src: F64, ref_tree: cKDTree, transform: F64, max_distance: float, workers: int = 1
                 ) -> tuple[float, float]:
    """Open3D ``evaluate_registration`` semantics: share of source points with a target point within
    max_distance, and the RMSE over those: -> (fitness, inlier_rmse)."""
    d, _ = ref_tree.query(apply_transform(transform, src), k=1, distance_upper_bound=max_distance, workers=workers)
    ok = np.isfinite(d)
    if not ok.any():
        return 0.0, 0.0
    return float(ok.mean()), float(np.sqrt((d[ok] ** 2).mean()))


def rotation_error_deg(r_est: F64, r_gt: F64) -> float:
    """Geodesic angle between rotations, degrees."""
    c = (np.trace(r_est.T @ r_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
