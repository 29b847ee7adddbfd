"""Tier 1: Procrustes round trip, RANSAC with outliers, ICP, correspondence extraction, fitness."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from service.pipeline.pose import (apply_transform, extract_correspondences, fitness_rmse, icp_point_to_plane,
                                   icp_point_to_point, make_transform, ransac_rigid, refine_icp, rotation_error_deg,
                                   rotvec_to_matrix, weighted_procrustes)
from tests.conftest import random_rigid


def test_weighted_procrustes_round_trip(rng):
    t = random_rigid(rng)
    src = rng.normal(size=(50, 3))
    ref = apply_transform(t, src)
    est = weighted_procrustes(src, ref, rng.uniform(0.1, 1, 50))
    np.testing.assert_allclose(est, t, atol=1e-9)
    back = weighted_procrustes(ref, src)
    np.testing.assert_allclose(back @ est, np.eye(4), atol=1e-9)
    assert np.isclose(np.linalg.det(est[:3, :3]), 1.0)


def test_procrustes_never_returns_a_reflection(rng):
    src = rng.normal(size=(30, 3))
    ref = src * np.array([1, 1, -1])                                       # a mirror image
    r = weighted_procrustes(src, ref)[:3, :3]
    assert np.isclose(np.linalg.det(r), 1.0)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)


def test_ransac_survives_70_percent_outliers(rng):
    t = random_rigid(rng)
    src = rng.uniform(-2, 2, (300, 3))
    ref = apply_transform(t, src) + rng.normal(0, 0.01, (300, 3))
    bad = rng.random(300) < 0.7
    ref[bad] = rng.uniform(-3, 3, (bad.sum(), 3))
    res = ransac_rigid(src, ref, np.ones(300), 0.05, 2000, np.random.default_rng(0))
    assert rotation_error_deg(res.transform_src_to_ref[:3, :3], t[:3, :3]) < 1.0
    assert np.linalg.norm(res.transform_src_to_ref[:3, 3] - t[:3, 3]) < 0.03
    assert res.inlier_mask[~bad].mean() > 0.9 and res.inlier_mask[bad].mean() < 0.05


def test_ransac_is_deterministic_given_seed(rng):
    src = rng.normal(size=(40, 3))
    ref = rng.normal(size=(40, 3))
    a = ransac_rigid(src, ref, np.ones(40), 0.3, 300, np.random.default_rng(5)).transform_src_to_ref
    b = ransac_rigid(src, ref, np.ones(40), 0.3, 300, np.random.default_rng(5)).transform_src_to_ref
    np.testing.assert_array_equal(a, b)


def test_ransac_with_too_few_correspondences():
    res = ransac_rigid(np.zeros((2, 3)), np.zeros((2, 3)), np.ones(2), 0.1, 10, np.random.default_rng(0))
    np.testing.assert_array_equal(res.transform_src_to_ref, np.eye(4))


def test_icp_refines_a_small_error(rng):
    ref = np.c_[rng.uniform(0, 2, 4000), rng.uniform(0, 2, 4000), 0.3 * np.sin(3 * rng.uniform(0, 2, 4000))]
    ref[:, 2] = 0.3 * np.sin(3 * ref[:, 0]) + 0.2 * np.cos(2 * ref[:, 1])
    small = np.eye(4)
    a = np.radians(2.0)
    small[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    small[:3, 3] = [0.02, -0.015, 0.01]
    src = apply_transform(np.linalg.inv(small), ref)
    est = icp_point_to_point(src, cKDTree(ref), ref, np.eye(4), 0.1, 50)
    assert rotation_error_deg(est[:3, :3], small[:3, :3]) < 0.3
    assert np.linalg.norm(est[:3, 3] - small[:3, 3]) < 0.01


def test_extract_correspondences_union_of_row_and_column_maxima():
    plan = np.array([[0.9, 0.05, 0.0], [0.1, 0.0, 0.02], [0.0, 0.3, 0.01]])
    corr = extract_correspondences(plan, 0.0)
    got = {(int(a), int(b)) for a, b, _ in corr}
    assert got == {(0, 0), (1, 0), (2, 1), (1, 2)}
    assert np.all(np.diff(corr[:, 2]) <= 0)
    assert len(extract_correspondences(plan, 0.25)) == 2


def test_fitness_rmse_matches_definition(rng):
    ref = rng.uniform(0, 1, (500, 3))
    src = ref + np.array([0.01, 0, 0])
    f, r = fitness_rmse(src, cKDTree(ref), np.eye(4), 0.05)
    assert f > 0.95 and abs(r - 0.01) < 0.005
    f2, _ = fitness_rmse(src + 10.0, cKDTree(ref), np.eye(4), 0.05)
    assert f2 == 0.0


def test_edge_check_keeps_rigid_triples_and_drops_distorted(rng):
    from service.pipeline.pose import _edge_consistent
    t = random_rigid(rng)
    src = rng.uniform(-1, 1, (30, 3))
    ref = apply_transform(t, src)
    idx = np.array([[0, 1, 2], [3, 4, 5]])
    assert _edge_consistent(src, ref, idx, 0.9).all()
    ref2 = ref.copy()
    ref2[4] += 0.8                                                         # one point moved far: sides disagree
    assert _edge_consistent(src, ref2, idx, 0.9).tolist() == [True, False]


def _wavy_surface(rng, n=4000):
    ref = np.c_[rng.uniform(0, 2, n), rng.uniform(0, 2, n), np.zeros(n)]
    ref[:, 2] = 0.3 * np.sin(3 * ref[:, 0]) + 0.2 * np.cos(2 * ref[:, 1])
    return ref


def test_point_to_plane_icp_is_tighter_than_point_to_point_in_few_steps(rng):
    """Source and target sampled independently from one surface (no exact point pairs, as two scans):
    point-to-plane lands within a fraction of the sample spacing in 10 steps; point-to-point does not."""
    ref, surf = _wavy_surface(rng), _wavy_surface(rng)
    small = make_transform(rotvec_to_matrix(np.radians([0.5, -1.0, 2.0])), np.array([0.02, -0.015, 0.01]))
    src = apply_transform(np.linalg.inv(small), surf)
    tree = cKDTree(ref)
    plane = icp_point_to_plane(src, tree, ref, np.eye(4), 0.1, 10)
    p2p = icp_point_to_point(src, tree, ref, np.eye(4), 0.1, 10)
    err = lambda t: (rotation_error_deg(t[:3, :3], small[:3, :3]), np.linalg.norm(t[:3, 3] - small[:3, 3]))  # noqa: E731
    assert err(plane)[0] < 0.1 and err(plane)[1] < 0.003
    assert err(plane)[1] < 0.5 * err(p2p)[1]


def test_point_to_plane_icp_does_not_slide_along_a_lone_plane(rng):
    """One plane constrains only its normal, roll and pitch: those are corrected, the rest is left alone
    (the ridge term), not pushed anywhere by noise."""
    ref = np.c_[rng.uniform(-1, 1, 3000), rng.uniform(-1, 1, 3000), np.zeros(3000)]
    init = make_transform(np.eye(3), np.array([0.03, -0.02, 0.04]))       # in-plane shift + 4 cm off the plane
    src = ref[:2000] + rng.normal(0, 0.001, (2000, 3))
    out = icp_point_to_plane(src, cKDTree(ref), ref, init, 0.1, 20)
    assert abs(out[2, 3]) < 0.002                                           # off-plane offset removed
    np.testing.assert_allclose(out[:2, 3], [0.03, -0.02], atol=0.005)       # in-plane offset kept
    assert rotation_error_deg(out[:3, :3], np.eye(3)) < 0.2


def test_refine_icp_dispatch(rng):
    ref = _wavy_surface(rng, 2000)
    tree, init = cKDTree(ref), make_transform(np.eye(3), np.array([0.01, 0.0, 0.02]))
    np.testing.assert_array_equal(refine_icp(ref, tree, ref, init, 0.1, 5, method="point_to_point"),
                                  icp_point_to_point(ref, tree, ref, init, 0.1, 5))
    np.testing.assert_array_equal(refine_icp(ref, tree, ref, init, 0.1, 5, dof="4"),       # constraints: point-to-point
                                  icp_point_to_point(ref, tree, ref, init, 0.1, 5, dof="4"))
    np.testing.assert_array_equal(refine_icp(ref, tree, ref, init, 0.1, 5), icp_point_to_plane(ref, tree, ref, init, 0.1, 5))
    with pytest.raises(ValueError, match="unknown ICP method"):
        refine_icp(ref, tree, ref, init, 0.1, 5, method="gicp")


def test_rotvec_to_matrix():
    r = rotvec_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(r @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(rotvec_to_matrix(np.zeros(3)), np.eye(3))


def test_rotvec_to_matrix_matches_opencv(rng):
    cv2 = pytest.importorskip("cv2")
    for _ in range(5):
        w = rng.normal(size=3) * rng.uniform(0.01, 3.0)
        np.testing.assert_allclose(rotvec_to_matrix(w), cv2.Rodrigues(w.reshape(3, 1))[0], atol=1e-12)


def test_icp_workers_do_not_change_the_answer(rng):
    ref, surf = _wavy_surface(rng), _wavy_surface(rng)
    init = make_transform(rotvec_to_matrix(np.radians([0.5, -1.0, 2.0])), np.array([0.02, -0.015, 0.01]))
    tree = cKDTree(ref)
    for fn in (icp_point_to_plane, icp_point_to_point):
        np.testing.assert_array_equal(fn(surf, tree, ref, init, 0.1, 10), fn(surf, tree, ref, init, 0.1, 10, workers=2))


def test_point_to_plane_tolerance_stops_early_within_it(rng):
    """A tolerance stops the loop once a step moves no point by more than it: fewer iterations, and the
    answer moves every point by about the tolerance at most relative to running to the 1 um stop."""
    import service.pipeline.pose as pose
    ref, surf = _wavy_surface(rng), _wavy_surface(rng)
    small = make_transform(rotvec_to_matrix(np.radians([0.5, -1.0, 2.0])), np.array([0.02, -0.015, 0.01]))
    src = apply_transform(np.linalg.inv(small), surf)
    tree = cKDTree(ref)
    counted = []
    orig = pose.rotvec_to_matrix
    pose.rotvec_to_matrix = lambda w: counted.append(1) or orig(w)                # one call per iteration
    try:
        full = icp_point_to_plane(src, tree, ref, np.eye(4), 0.1, 50)
        n_full = len(counted)
        counted.clear()
        loose = icp_point_to_plane(src, tree, ref, np.eye(4), 0.1, 50, tolerance=1e-4)
        n_loose = len(counted)
    finally:
        pose.rotvec_to_matrix = orig
    assert n_loose < n_full
    assert np.abs(apply_transform(full, src) - apply_transform(loose, src)).max() < 5e-4
