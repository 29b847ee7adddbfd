"""Tier 1, NumPy only: voxel grid, FPS, kNN against brute force; invariance of the backbone inputs."""
from __future__ import annotations

import numpy as np

from service.pipeline.preprocess import (farthest_point_sample, knn_indices, mutual_nn_matches, prepare_cloud,
                                         voxel_downsample)
from tests.conftest import random_rigid

PRE = {"voxel_size": 0.025, "feature_voxel": 0.05, "coarse_voxel": 0.125, "max_superpoints": 64, "normal_k": 16,
       "patch_k": 16, "patch_radius": 0.3, "match_radius": 0.075}


def scene(rng: np.random.Generator, n: int = 6000) -> np.ndarray:
    floor = np.c_[rng.uniform(0, 2, n // 2), rng.uniform(0, 1.5, n // 2), rng.normal(0, 0.002, n // 2)]
    wall = np.c_[rng.uniform(0, 2, n // 4), rng.normal(0, 0.002, n // 4), rng.uniform(0, 1.2, n // 4)]
    ball = rng.normal(0, 1, (n // 4, 3))
    ball = ball / np.linalg.norm(ball, axis=1, keepdims=True) * 0.2 + [1.0, 0.8, 0.25]
    return np.concatenate([floor, wall, ball])


def test_voxel_downsample_matches_brute_force(rng):
    pts = rng.uniform(0, 1, (2000, 3))
    got = voxel_downsample(pts, 0.2)
    keys = np.floor(pts / 0.2).astype(int)
    want = np.array([pts[(keys == k).all(1)].mean(0) for k in np.unique(keys, axis=0)])
    assert len(got) == len(want)
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(want, axis=0), atol=1e-12)


def test_fps_matches_brute_force(rng):
    pts = rng.normal(size=(300, 3)).astype(np.float32)
    idx = farthest_point_sample(pts, 20)
    p = pts.astype(np.float64)
    want = [int(np.argmin(((p - p.mean(0)) ** 2).sum(1)))]
    for _ in range(19):
        d = np.min(((p[:, None] - p[want][None]) ** 2).sum(-1), axis=1)
        want.append(int(np.argmax(d)))
    np.testing.assert_array_equal(idx, want)
    assert len(set(idx.tolist())) == 20


def test_knn_matches_brute_force(rng):
    q, s = rng.normal(size=(50, 3)), rng.normal(size=(400, 3))
    got = knn_indices(q, s, 8)
    d = ((q[:, None] - s[None]) ** 2).sum(-1)
    want = np.argsort(d, axis=1)[:, :8]
    np.testing.assert_array_equal(np.sort(got, 1), np.sort(want, 1))


def test_knn_pads_when_support_is_small(rng):
    got = knn_indices(rng.normal(size=(4, 3)), rng.normal(size=(3, 3)), 5)
    assert got.shape == (4, 5) and got.max() < 3


def test_features_are_rotation_invariant(rng):
    pts = scene(rng)
    pre = {**PRE, "max_superpoints": 100_000}                             # no FPS: compare whole grids
    a = prepare_cloud(pts - pts.mean(0), pre)
    t = random_rigid(rng)
    moved = pts @ t[:3, :3].T
    b = prepare_cloud(moved - moved.mean(0), pre)
    # the voxel grids are axis-aligned, so superpoints differ slightly; compare the features of nearest twins
    a_c_rot = a.points_c.astype(np.float64) @ t[:3, :3].T
    m = mutual_nn_matches(a_c_rot, b.points_c.astype(np.float64), 0.05)
    assert len(m) > 0.3 * len(a.points_c), f"only {len(m)} of {len(a.points_c)} superpoints have a twin"
    fa, fb = a.point_feats[m[:, 0]], b.point_feats[m[:, 1]]
    assert np.median(np.abs(fa - fb)) < 0.05
    # the exact check: features of the same neighbourhood are identical up to float error after rotation
    from service.pipeline.preprocess import eigen_features, knn_indices as knn, patch_features, pca_frames
    feat = pts[:500]
    nidx = knn(feat, feat, 16)
    n1, e1 = pca_frames(feat[nidx])
    rf = feat @ t[:3, :3].T
    n2, e2 = pca_frames(rf[nidx])
    p1, q1, _ = patch_features(feat[:40], feat, n1, eigen_features(e1), nidx[:40], 0.3)
    p2, q2, _ = patch_features(rf[:40], rf, n2, eigen_features(e2), nidx[:40], 0.3)
    np.testing.assert_allclose(p1, p2, atol=2e-4)
    np.testing.assert_allclose(q1, q2, atol=2e-4)


def test_features_are_normal_sign_invariant(rng):
    from service.pipeline.preprocess import eigen_features, patch_features, pca_frames
    pts = scene(rng)[:800]
    nidx = knn_indices(pts, pts, 16)
    n, e = pca_frames(pts[nidx])
    flip = np.where(rng.random(len(n)) < 0.5, -1.0, 1.0)[:, None]
    p1, _, _ = patch_features(pts[:30], pts, n, eigen_features(e), nidx[:30], 0.3)
    p2, _, _ = patch_features(pts[:30], pts, n * flip, eigen_features(e), nidx[:30], 0.3)
    np.testing.assert_allclose(p1, p2, atol=1e-6)


def test_prepare_cloud_shapes(rng):
    ci = prepare_cloud(scene(rng), PRE)
    n = len(ci.points_c)
    assert 8 < n <= PRE["max_superpoints"]
    assert ci.patch_feats.shape == (n, PRE["patch_k"], 7) and ci.point_feats.shape == (n, 4)
    assert ci.patch_feats.dtype == np.float32 and np.isfinite(ci.patch_feats).all()


def test_mutual_nn_matches_exact():
    a = np.array([[0, 0, 0], [1, 0, 0], [5, 5, 5]], float)
    b = np.array([[0.01, 0, 0], [1.02, 0, 0], [0.02, 0, 0]])
    m = mutual_nn_matches(a, b, 0.05)
    np.testing.assert_array_equal(m, [[0, 0], [1, 1]])


def _oriented(p: np.ndarray, centre: np.ndarray | None = None) -> np.ndarray:
    from service.pipeline.preprocess import eigen_features, oriented_patch_features, orient_towards, pca_frames
    nidx = knn_indices(p, p, 16)
    n, e = pca_frames(p[nidx])
    c = p.mean(0) if centre is None else centre
    return oriented_patch_features(p[:60], p, orient_towards(n, p, c), eigen_features(e), knn_indices(p[:60], p, 32),
                                   0.3, c)[0]


def test_oriented_features_are_rotation_invariant_but_see_a_mirror(rng):
    pts = scene(rng)[:1500]
    pts = pts - pts.mean(0)
    a = _oriented(pts)
    assert a.shape == (60, 32, 9) and np.isfinite(a).all()
    t = random_rigid(rng)
    np.testing.assert_allclose(_oriented(pts @ t[:3, :3].T), a, atol=2e-4)
    # a reflection flips the local y coordinate and the triple product, and nothing else
    b = _oriented(pts * [-1.0, 1.0, 1.0])
    np.testing.assert_allclose(np.delete(b, [2, 7], axis=2), np.delete(a, [2, 7], axis=2), atol=2e-4)
    np.testing.assert_allclose(b[..., [2, 7]], -a[..., [2, 7]], atol=2e-4)
    assert np.abs(a[..., [2, 7]]).mean() > 0.01          # ... which are not all zero, so the mirror is seen


def test_oriented_normals_point_at_the_centroid(rng):
    from service.pipeline.preprocess import orient_towards
    n = rng.normal(size=(50, 3))
    p = rng.normal(size=(50, 3))
    o = orient_towards(n, p, np.zeros(3))
    assert (np.einsum("md,md->m", o, -p) >= 0).all()
    np.testing.assert_allclose(np.abs(o), np.abs(n))


def test_prepare_cloud_feature_sets(rng):
    import pytest
    pts = scene(rng)
    ppf = prepare_cloud(pts, PRE)
    assert prepare_cloud(pts, {**PRE, "features": "ppf"}).patch_feats.tobytes() == ppf.patch_feats.tobytes()
    o = prepare_cloud(pts, {**PRE, "features": "oriented"})
    np.testing.assert_array_equal(o.points_c, ppf.points_c)
    assert o.patch_feats.shape == (len(o.points_c), PRE["patch_k"], 9) and np.isfinite(o.patch_feats).all()
    # the superpoint normals are the same axes, now oriented towards the centroid
    np.testing.assert_allclose(np.abs((o.normals_c * ppf.normals_c).sum(1)), 1.0, atol=1e-5)
    with pytest.raises(ValueError, match="unknown preprocess.features"):
        prepare_cloud(pts, {**PRE, "features": "shot"})
