"""NumPy point preprocessing: voxel grids, FPS, kNN, PCA normals and the rotation-invariant patch features
that feed ``backbone.onnx``.

This module is the only copy of these operations: the torch training code imports it too (the service never
imports torch or ``models/``, but ``models/`` may import NumPy code from here), so train-time and serve-time
inputs are identical by construction.

Why rotation-invariant inputs: a registration service gets the source in an arbitrary frame. A small CPU
model cannot learn SO(3) invariance from augmentation in a 90-minute budget, so the local encoder sees only
quantities that do not change under rotation (distances, |cos| of angles between PCA normals and offsets,
eigenvalue ratios), in the spirit of PPFNet / RIGA. PCA normals have an arbitrary sign, so every feature is
also invariant to flipping either normal.

Two feature sets, picked by ``preprocess.features`` in the manifest (absent: "ppf", every model before it):

* "ppf": the above. Distances and |cos| are also invariant to *reflections*, so a backbone fed only these
  cannot tell a shape from its mirror image: a left arm from a right arm of a body, a room from its mirror.
* "oriented": normals oriented towards the cloud's centroid (a rotation-equivariant rule, so the sign is no
  longer arbitrary) and each patch described in a right-handed local reference frame (the oriented normal,
  the patch's principal axis signed by its skewness, their cross product; SHOT / TOLDI style): the local
  coordinates of each neighbour, signed cosines and the triple product (n_c x d) . n_p. Still invariant to
  rotations, no longer to reflections (``tests/service/test_preprocess.py`` checks both).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

PATCH_FEAT_DIM = 7
POINT_FEAT_DIM = 4
FEATURE_SETS = {"ppf": PATCH_FEAT_DIM, "oriented": 9}   # feature set -> per-neighbour patch feature width


def voxel_downsample(points: NDArray[np.floating], voxel: float) -> NDArray[np.floating]:
    """Mean of the points in each occupied voxel: (n, 3) -> (m, 3), same dtype, m <= n, order by voxel key."""
    return voxel_downsample_with_index(points, voxel)[0]


def voxel_downsample_with_index(points: NDArray[np.floating], voxel: float) -> tuple[NDArray[np.floating], I64]:
    """As ``voxel_downsample``, plus the index of one input point inside each voxel: -> (m, 3), (m,) int64."""
    out, first, _ = voxel_means(points, voxel)
    return out, first


def voxel_means(points: NDArray[np.floating], voxel: float, values: NDArray[np.floating] | None = None
                ) -> tuple[NDArray[np.floating], I64, NDArray[np.floating] | None]:
    """Voxel means of the points (m, 3) (same dtype), one input index per voxel (m,), and the voxel means of
    per-point ``values`` (n, c) -> (m, c) float64 (None without values)."""
    if len(points) == 0:
        return points, np.zeros(0, dtype=np.int64), None if values is None else np.zeros((0, values.shape[1]))
    keys = np.floor(points / voxel).astype(np.int64)                       # (n, 3)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]      # (n,), unique per voxel
    _, first, inv, counts = np.unique(flat, return_index=True, return_inverse=True, return_counts=True)

    def means(cols: NDArray[np.floating]) -> F64:
        out = np.stack([np.bincount(inv, weights=cols[:, a], minlength=len(counts)) for a in range(cols.shape[1])],
                       axis=1)
        return out / counts[:, None]

    vals = None if values is None else means(np.asarray(values, dtype=np.float64))
    return means(points).astype(points.dtype), first.astype(np.int64), vals


def farthest_point_sample(points: F32, k: int) -> I64:
    """Indices of k points by farthest point sampling, starting at the point nearest the centroid: (n, 3) -> (k,)."""
    n = len(points)
    if k >= n:
        return np.arange(n, dtype=np.int64)
    p = points.astype(np.float64)
    idx = np.empty(k, dtype=np.int64)
    idx[0] = int(np.argmin(((p - p.mean(0)) ** 2).sum(1)))
    d2 = ((p - p[idx[0]]) ** 2).sum(1)                                    # (n,) squared distance to the set
    for i in range(1, k):
        idx[i] = int(np.argmax(d2))
        d2 = np.minimum(d2, ((p - p[idx[i]]) ** 2).sum(1))
    return idx


def knn_indices(query: NDArray[np.floating], support: NDArray[np.floating], k: int) -> I64:
    """Indices of the k nearest support points, nearest first: query (m, 3), support (n, 3) -> (m, k) int64."""
    k_eff = min(k, len(support))
    _, idx = cKDTree(support).query(query, k=k_eff)
    idx = np.asarray(idx, dtype=np.int64).reshape(len(query), k_eff)
    if k_eff < k:                                                          # too few points: repeat the nearest
        idx = np.concatenate([idx, np.repeat(idx[:, :1], k - k_eff, axis=1)], axis=1)
    return idx


def pca_axes(neigh: F64) -> tuple[F64, F64]:
    """Eigen-decomposition of neighbourhood covariances: (m, k, 3) -> eigenvectors (m, 3, 3) as columns and
    eigenvalues (m, 3), both ascending."""
    c = neigh - neigh.mean(axis=1, keepdims=True)                          # (m, k, 3)
    cov = np.einsum("mki,mkj->mij", c, c) / neigh.shape[1]                 # (m, 3, 3)
    evals, evecs = np.linalg.eigh(cov)                                     # ascending
    return evecs, np.clip(evals, 0.0, None)


def pca_frames(neigh: F64) -> tuple[F64, F64]:
    """(m, k, 3) -> normals (m, 3) (smallest axis, sign arbitrary), eigenvalues ascending (m, 3)."""
    evecs, evals = pca_axes(neigh)
    return evecs[:, :, 0], evals


def orient_towards(normals: F64, points: F64, centre: F64) -> F64:
    """Flip each normal (m, 3) to point towards ``centre`` (3,) from its point (m, 3); exactly perpendicular
    ones keep their sign."""
    s = np.einsum("md,md->m", normals, centre[None, :] - points)
    return normals * np.where(s < 0, -1.0, 1.0)[:, None]


def eigen_features(evals: F64) -> F64:
    """Linearity, planarity, scattering from ascending eigenvalues: (m, 3) -> (m, 3) in [0, 1]."""
    l3, l2, l1 = evals[:, 0], evals[:, 1], evals[:, 2]
    l1s = l1 + 1e-12
    return np.stack([(l1 - l2) / l1s, (l2 - l3) / l1s, l3 / l1s], axis=1)


@dataclass(frozen=True)
class CloudInputs:
    """One cloud, ready for the backbone. All float32, in the cloud's (re-centred) frame."""

    points_f: F32        # (n_f, 3) fine-grid points (refinement, fitness)
    points_c: F32        # (N, 3) superpoints
    patch_feats: F32     # (N, k, PATCH_FEAT_DIM)
    point_feats: F32     # (N, POINT_FEAT_DIM)
    normals_c: F32       # (N, 3) PCA normal of each superpoint's patch (sign: "ppf" any, "oriented" to the centre)
    points_f_index: I64 | None = None  # (n_f,) an input point inside each fine voxel (for reporting indices)
    patch_colors: F32 | None = None    # (N, k, 3) RGB in [0, 1] of each patch neighbour (given colours only)


def patch_features(points_c: F64, feat_points: F64, feat_normals: F64, feat_eig: F64,
                   patch_idx: I64, radius: float) -> tuple[F32, F32, F32]:
    """Rotation- and normal-sign-invariant features of each superpoint's neighbourhood.

    points_c (N, 3), feat_points/normals/eig (n, 3), patch_idx (N, k) -> patch (N, k, 7), point (N, 4),
    and the patch normals (N, 3) (rotation-covariant; the backbone only uses their |cos| with offsets).
    """
    neigh, d, dist, d_hat, n_p = _neighbourhoods(points_c, feat_points, feat_normals, patch_idx)
    n_c, ev_c = pca_frames(neigh)                                          # (N, 3), (N, 3)
    c1, c2, c3 = _cosines(n_c, d_hat, n_p)
    height = np.einsum("nd,nkd->nk", n_c, d)
    planarity_p = feat_eig[patch_idx][..., 1]                              # (N, k)
    patch = np.stack([dist / radius, np.abs(c1), np.abs(c2), np.abs(c3), c1 * c2 * c3,
                      np.abs(height) / radius, planarity_p], axis=2)       # (N, k, 7)
    return patch.astype(np.float32), _point_features(ev_c, radius), n_c.astype(np.float32)


def _neighbourhoods(points_c: F64, feat_points: F64, feat_normals: F64,
                    patch_idx: I64) -> tuple[F64, F64, F64, F64, F64]:
    """Both feature sets' patch geometry: neighbours (N, k, 3), offsets d from the superpoint (N, k, 3), |d|
    (N, k), unit offsets (N, k, 3) and the neighbours' normals (N, k, 3)."""
    neigh = feat_points[patch_idx]                                         # (N, k, 3)
    d = neigh - points_c[:, None, :]                                       # (N, k, 3)
    dist = np.linalg.norm(d, axis=2)                                       # (N, k)
    d_hat = d / (dist[..., None] + 1e-9)
    return neigh, d, dist, d_hat, feat_normals[patch_idx]


def _cosines(n_c: F64, d_hat: F64, n_p: F64) -> tuple[F64, F64, F64]:
    """n_c . d^, n_p . d^, n_c . n_p: (N, 3), (N, k, 3), (N, k, 3) -> three (N, k)."""
    return (np.einsum("nd,nkd->nk", n_c, d_hat), np.einsum("nkd,nkd->nk", n_p, d_hat),
            np.einsum("nd,nkd->nk", n_c, n_p))


def _point_features(ev_c: F64, radius: float) -> F32:
    """Per-superpoint features from its patch's eigenvalues (N, 3): linearity, planarity, scattering, spread."""
    spread = np.sqrt(ev_c.sum(axis=1)) / radius
    return np.concatenate([eigen_features(ev_c), spread[:, None]], axis=1).astype(np.float32)  # (N, 4)


def oriented_patch_features(points_c: F64, feat_points: F64, feat_normals: F64, feat_eig: F64,
                            patch_idx: I64, radius: float, centre: F64) -> tuple[F32, F32, F32]:
    """Feature set "oriented" (module docstring): ``feat_normals`` already oriented towards ``centre`` (3,).

    -> patch (N, k, 9) = [|d| / r, local x, y, z / r, n_c . d^, n_p . d^, n_c . n_p, (n_c x d^) . n_p,
    planarity], point (N, 4) as "ppf", and the oriented superpoint normals n_c (N, 3). The local frame: z = n_c
    (the patch's PCA normal towards ``centre``), x = its largest axis with the sign of its third moment (the
    patch's skew; on symmetric patches the sign is a coin flip, which training sees too), y = z x x.
    """
    neigh, d, dist, d_hat, n_p = _neighbourhoods(points_c, feat_points, feat_normals, patch_idx)
    evecs, ev_c = pca_axes(neigh)
    z = orient_towards(evecs[:, :, 0], points_c, centre)                   # (N, 3)
    x = evecs[:, :, 2]
    skew = (np.einsum("nkd,nd->nk", neigh - neigh.mean(axis=1, keepdims=True), x) ** 3).sum(axis=1)
    x = x * np.where(skew < 0, -1.0, 1.0)[:, None]
    y = np.cross(z, x)
    local = [np.einsum("nd,nkd->nk", a, d) / radius for a in (x, y, z)]
    c1, c2, c3 = _cosines(z, d_hat, n_p)
    triple = np.einsum("nkd,nkd->nk", np.cross(np.broadcast_to(z[:, None, :], d_hat.shape), d_hat), n_p)
    planarity_p = feat_eig[patch_idx][..., 1]                              # (N, k)
    patch = np.stack([dist / radius, *local, c1, c2, c3, triple, planarity_p], axis=2)   # (N, k, 9)
    return patch.astype(np.float32), _point_features(ev_c, radius), z.astype(np.float32)


def prepare_cloud(points: NDArray[np.floating], cfg: Mapping[str, Any],
                  colors: NDArray[np.floating] | None = None) -> CloudInputs:
    """Raw (n, 3) points in metres (already re-centred) -> CloudInputs, using ``config["preprocess"]`` values.

    ``colors`` (n, 3) RGB in [0, 1]: averaged over the same voxels as the points (fine, then feature grid)
    into ``patch_colors``, the colour of each superpoint's patch neighbours."""
    p = np.asarray(points, dtype=np.float64)
    if colors is not None and np.shape(colors) != p.shape:
        raise ValueError(f"colors must be (n, 3) like the points, got {np.shape(colors)} for {p.shape}")
    points_f, f_index, col_f = voxel_means(p, float(cfg["voxel_size"]), colors)
    feat, _, col_feat = voxel_means(points_f, float(cfg["feature_voxel"]), col_f)
    nk = int(cfg["normal_k"])
    nidx = knn_indices(feat, feat, nk)                                     # (n, nk)
    normals, evals = pca_frames(feat[nidx])
    eig = eigen_features(evals)
    coarse = voxel_downsample(feat, float(cfg["coarse_voxel"]))
    keep = farthest_point_sample(coarse.astype(np.float32), int(cfg["max_superpoints"]))
    points_c = coarse[np.sort(keep)]                                        # (N, 3)
    pidx = knn_indices(points_c, feat, int(cfg["patch_k"]))                # (N, k)
    features = str(cfg.get("features", "ppf"))
    if features == "oriented":
        centre = feat.mean(axis=0)
        patch, point, n_c = oriented_patch_features(points_c, feat, orient_towards(normals, feat, centre), eig,
                                                    pidx, float(cfg["patch_radius"]), centre)
    elif features == "ppf":
        patch, point, n_c = patch_features(points_c, feat, normals, eig, pidx, float(cfg["patch_radius"]))
    else:
        raise ValueError(f"unknown preprocess.features {features!r}: one of {sorted(FEATURE_SETS)}")
    pcol = None if col_feat is None else col_feat[pidx].astype(np.float32)   # (N, k, 3)
    return CloudInputs(points_f.astype(np.float32), points_c.astype(np.float32), patch, point, n_c, f_index, pcol)


def mutual_nn_matches(src_c: F64, ref_c: F64, radius: float) -> I64:
    """Mutual nearest neighbours closer than radius: (N, 3), (M, 3) -> (P, 2) int64 [src_idx, ref_idx]."""
    if len(src_c) == 0 or len(ref_c) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    d_sr, j = cKDTree(ref_c).query(src_c, k=1)
    _, i_back = cKDTree(src_c).query(ref_c, k=1)
    i = np.arange(len(src_c))
    ok = (i_back[j] == i) & (d_sr < radius)
    return np.stack([i[ok], j[ok]], axis=1).astype(np.int64)
