"""Tests for the procedural image-to-cloud RGB-D generator (models/data/rgbd.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from models.data import deforming, synthetic
from models.data import rgbd
from models.data.rgbd import TEST_SEEDS, TRAIN_SEEDS, RGBDSample, make_rgbd_sample

SEEDS = (5, 17, 3_000_001)  # two train rooms, one test room
W, H = 160, 120


@pytest.fixture(scope="module")
def samples() -> dict[int, RGBDSample]:
    return {s: make_rgbd_sample(s, W, H) for s in SEEDS}


def _cloud_in_camera(s: RGBDSample) -> np.ndarray:
    T = s.T_cloud_to_camera
    return s.cloud @ T[:3, :3].T + T[:3, 3]


def _query_in_cloud(s: RGBDSample, T_cloud_to_camera: np.ndarray | None = None) -> np.ndarray:
    """Valid query pixels back-projected with K and mapped into the cloud frame."""
    pts, _ = rgbd.backproject(s.depth, s.K)
    Ti = np.linalg.inv(s.T_cloud_to_camera if T_cloud_to_camera is None else T_cloud_to_camera)
    return pts @ Ti[:3, :3].T + Ti[:3, 3]


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_seed_ranges_disjoint() -> None:
    assert len(TRAIN_SEEDS) == 100_000 and len(TEST_SEEDS) == 1_000
    assert set(TEST_SEEDS).isdisjoint(TRAIN_SEEDS)
    assert set(TEST_SEEDS).isdisjoint(synthetic.TEST_SEEDS)
    assert set(TEST_SEEDS).isdisjoint(deforming.TEST_SEEDS)


def test_deterministic(samples: dict[int, RGBDSample]) -> None:
    a, b = samples[SEEDS[0]], make_rgbd_sample(SEEDS[0], W, H)
    for name in ("image", "depth", "K", "T_cloud_to_camera", "cloud", "cloud_colors"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.overlap == b.overlap and a.seed == b.seed == SEEDS[0]
    c = samples[SEEDS[1]]
    assert not np.array_equal(a.T_cloud_to_camera, c.T_cloud_to_camera)
    assert a.image.shape == c.image.shape and not np.array_equal(a.image, c.image)


def test_contract(samples: dict[int, RGBDSample]) -> None:
    for s in samples.values():
        assert s.image.shape == (H, W, 3) and s.image.dtype == np.uint8
        assert s.depth.shape == (H, W) and s.depth.dtype == np.uint16
        assert s.K.shape == (3, 3) and s.K.dtype == np.float64
        assert s.T_cloud_to_camera.shape == (4, 4) and s.T_cloud_to_camera.dtype == np.float64
        R = s.T_cloud_to_camera[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(s.T_cloud_to_camera[3], [0, 0, 0, 1])
        assert s.cloud.ndim == 2 and s.cloud.shape[1] == 3 and s.cloud.dtype == np.float64
        assert np.isfinite(s.cloud).all() and len(s.cloud) > 10_000
        assert s.cloud_colors.shape == s.cloud.shape and s.cloud_colors.dtype == np.uint8
        assert 0.0 <= s.overlap <= 1.0
        valid = s.depth > 0
        assert valid.mean() > 0.5
        assert s.depth[valid].min() >= 400 and s.depth[valid].max() <= 4000  # sensor range, millimetres
        # Voxelised to 1 cm: no two cloud points share a voxel.
        cells = np.floor(s.cloud / synthetic.VOXEL_SIZE).astype(np.int64)
        assert len(np.unique(cells, axis=0)) == len(cells)


def test_intrinsics() -> None:
    K = rgbd.intrinsics(640, 480)
    np.testing.assert_allclose(K, [[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
    np.testing.assert_allclose(rgbd.intrinsics(160, 120), [[146.25, 0, 80.0], [0, 146.25, 60.0], [0, 0, 1]])
    # K back-projects pixel (u, v) onto the renderer's ray through that pixel.
    cam, K = rgbd.camera_for(W, H), rgbd.intrinsics(W, H)
    rays = cam.ray_grid()
    v, u = np.mgrid[0:H, 0:W]
    np.testing.assert_allclose(rays[..., 0], (u - K[0, 2]) / K[0, 0], atol=1e-12)
    np.testing.assert_allclose(rays[..., 1], (v - K[1, 2]) / K[1, 1], atol=1e-12)


def test_poses_do_not_depend_on_resolution(samples: dict[int, RGBDSample]) -> None:
    big = make_rgbd_sample(SEEDS[0], 320, 240)
    assert big.image.shape == (240, 320, 3) and big.depth.shape == (240, 320)
    np.testing.assert_array_equal(big.T_cloud_to_camera, samples[SEEDS[0]].T_cloud_to_camera)
    np.testing.assert_allclose(big.K[:2], 2 * samples[SEEDS[0]].K[:2])
    assert len(big.cloud) > len(samples[SEEDS[0]].cloud)  # denser frames, same 1 cm voxels


def test_cloud_views_are_not_the_query(samples: dict[int, RGBDSample]) -> None:
    """The cloud's frame (first cloud camera) is 0.3-1 m and 10-40 degrees from the query camera."""
    for s in samples.values():
        T = s.T_cloud_to_camera
        assert 0.3 - 1e-9 <= np.linalg.norm(T[:3, 3]) <= 1.0 + 1e-9
        assert 10.0 - 1e-6 <= _angle_deg(T[:3, :3]) <= 40.0 + 1e-6
        # The cloud is in the first cloud camera's frame: mostly in front of it.
        assert np.mean(s.cloud[:, 2] > 0.3) > 0.6


def test_ground_truth_aligns_query_depth_with_cloud(samples: dict[int, RGBDSample]) -> None:
    for s in samples.values():
        tree = cKDTree(s.cloud)
        dist, _ = tree.query(_query_in_cloud(s), distance_upper_bound=1.0)
        overlapping = dist < synthetic.OVERLAP_RADIUS
        assert overlapping.mean() == pytest.approx(s.overlap, abs=1e-9)
        assert 0.25 <= s.overlap <= 0.98
        # Inside the overlap region the GT puts points right onto the cloud ...
        assert np.mean(dist[overlapping] < 0.03) > 0.8
        assert np.median(dist[overlapping]) < 0.015  # about the cloud's point spacing at this resolution
        # ... and a small pose error (5 degrees of tilt, 10 cm mostly along the view) visibly breaks that.
        c, sn = np.cos(np.radians(5.0)), np.sin(np.radians(5.0))
        err = np.eye(4)
        err[:3, :3] = [[1, 0, 0], [0, c, -sn], [0, sn, c]]
        err[:3, 3] = [0.03, 0.03, 0.1]
        d_bad, _ = tree.query(_query_in_cloud(s, err @ s.T_cloud_to_camera), distance_upper_bound=1.0)
        assert np.mean(d_bad < 0.03) < 0.7 * np.mean(dist < 0.03)


def test_overlap_is_mostly_moderate() -> None:
    ov = np.array([make_rgbd_sample(s, 80, 60).overlap for s in TEST_SEEDS[:8]])
    assert np.all(ov > 0.2), ov
    assert np.mean((ov >= 0.3) & (ov <= 0.95)) >= 0.75, ov


def test_cloud_colours_match_the_image(samples: dict[int, RGBDSample]) -> None:
    """A cloud point projected into the query with the GT has the colour of the pixel it lands on."""
    for s in samples.values():
        p = _cloud_in_camera(s)
        z = p[:, 2]
        front = z > 0.3
        u = np.round(s.K[0, 0] * p[front, 0] / z[front] + s.K[0, 2]).astype(int)
        v = np.round(s.K[1, 1] * p[front, 1] / z[front] + s.K[1, 2]).astype(int)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        u, v, zf, col = u[inside], v[inside], z[front][inside], s.cloud_colors[front][inside]
        dz = s.depth[v, u] / 1000.0
        visible = (dz > 0) & (np.abs(dz - zf) < 0.02)  # not occluded in the query
        assert visible.sum() > 1000
        a, b = s.image[v[visible], u[visible]].astype(float), col[visible].astype(float)
        corr = np.corrcoef(a.mean(axis=1), b.mean(axis=1))[0, 1]
        assert corr > 0.7, corr
        shuffled = np.abs(a - b[np.random.default_rng(0).permutation(len(b))]).mean()
        assert np.abs(a - b).mean() < 0.5 * shuffled


def test_render_labels_matches_render_depth() -> None:
    scene = synthetic.make_scene(SEEDS[0])
    cam = rgbd.camera_for(W, H)
    T = synthetic._pose_matrix(synthetic._ViewParams(np.array([scene.room[0] / 2, scene.room[1] / 2, 1.4]),
                                                     0.3, -0.3, 0.02))
    depth, prim = rgbd.render_labels(scene, cam, T)
    np.testing.assert_array_equal(depth, synthetic.render_depth(scene, cam, T))
    assert prim.dtype == np.int32 and prim.min() >= 0 and prim.max() < scene.num_primitives


def test_texture_is_rich_but_has_plain_areas(samples: dict[int, RGBDSample]) -> None:
    for s in samples.values():
        gray = s.image.astype(float).mean(axis=2)
        assert s.image.std() > 20.0
        grad = np.hypot(np.diff(gray, axis=0)[:, :-1], np.diff(gray, axis=1)[:-1])
        assert np.mean(grad > 10.0) > 0.04  # edges and texture for local descriptors ...
        assert np.mean(grad < 3.0) > 0.1  # ... and smooth regions too


def test_primitives_get_different_colours() -> None:
    """Big visible primitives of a view differ in mean colour, and the image is shaded from the albedo."""
    seed = SEEDS[1]
    scene = synthetic.make_scene(seed)
    look = rgbd.make_look(scene, seed)
    cam = rgbd.camera_for(W, H)
    T = synthetic._pose_matrix(synthetic._ViewParams(np.array([scene.room[0] / 2, scene.room[1] / 2, 1.5]),
                                                     1.0, -0.35, 0.0))
    image, depth, prim = rgbd.render_image(scene, look, cam, T, np.random.default_rng(0))
    assert image.shape == (H, W, 3) and np.isfinite(depth).all()
    ids, counts = np.unique(prim, return_counts=True)
    big = ids[counts >= 40]
    means = np.array([image[prim == k].astype(float).mean(axis=0) for k in big])
    assert len(big) >= 5
    dist = np.linalg.norm(means[:, None] - means[None], axis=-1)[np.triu_indices(len(big), 1)]
    assert np.mean(dist > 15.0) > 0.6
    # Materials are a per-room property: the same look every time, differing between rooms.
    again = rgbd.make_look(scene, seed)
    np.testing.assert_array_equal(again.materials.color_a, look.materials.color_a)
    assert len(np.unique(look.materials.pattern)) >= 3
