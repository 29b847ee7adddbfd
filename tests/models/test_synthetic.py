"""Tests for the synthetic 3DMatch-like fragment generator (models/data/synthetic.py)."""

from __future__ import annotations

import numpy as np
import pytest

from models.data import synthetic as syn
from models.data.synthetic import (
    TEST_SEEDS,
    TRAIN_SEEDS,
    Fragment,
    FragmentPair,
    make_scene_fragments,
    pair_overlap,
    random_rotation,
    sample_pairs,
)

SEEDS = (3, 11, 1_000_002)  # two train scenes, one test scene
NUM_FRAGMENTS = 6


@pytest.fixture(scope="module")
def scenes() -> dict[int, list[Fragment]]:
    return {s: make_scene_fragments(s, NUM_FRAGMENTS) for s in SEEDS}


def _rel(a: Fragment, b: Fragment) -> np.ndarray:
    """T mapping fragment a's frame into fragment b's frame."""
    return np.linalg.inv(b.T_frag_to_world) @ a.T_frag_to_world


def _to_world(f: Fragment) -> np.ndarray:
    T = f.T_frag_to_world
    return f.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def test_seed_ranges_disjoint() -> None:
    assert len(TRAIN_SEEDS) == 100_000 and len(TEST_SEEDS) == 1_000
    assert set(TRAIN_SEEDS).isdisjoint(TEST_SEEDS)
    assert max(TRAIN_SEEDS) < min(TEST_SEEDS)


def test_deterministic(scenes: dict[int, list[Fragment]]) -> None:
    seed = SEEDS[0]
    again = make_scene_fragments(seed, NUM_FRAGMENTS)
    for a, b in zip(scenes[seed], again):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.T_frag_to_world, b.T_frag_to_world)
    # A prefix does not depend on how many fragments are requested.
    prefix = make_scene_fragments(seed, 2)
    for a, b in zip(scenes[seed][:2], prefix):
        np.testing.assert_array_equal(a.points, b.points)
    # Different seeds give different scenes.
    assert not np.array_equal(scenes[SEEDS[0]][0].points[:100], scenes[SEEDS[1]][0].points[:100])


def test_fragment_contract(scenes: dict[int, list[Fragment]]) -> None:
    for frags in scenes.values():
        assert len(frags) == NUM_FRAGMENTS
        for f in frags:
            assert f.points.dtype == np.float32 and f.points.ndim == 2 and f.points.shape[1] == 3
            assert f.T_frag_to_world.dtype == np.float64 and f.T_frag_to_world.shape == (4, 4)
            assert np.isfinite(f.points).all()
            R = f.T_frag_to_world[:3, :3]
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            np.testing.assert_allclose(f.T_frag_to_world[3], [0, 0, 0, 1])
            assert np.linalg.det(R) == pytest.approx(1.0)


def test_metric_scale_and_size(scenes: dict[int, list[Fragment]]) -> None:
    for frags in scenes.values():
        for f in frags:
            assert 15_000 <= len(f.points) <= 100_000
            extent = np.ptp(f.points, axis=0)
            assert 1.0 <= extent.max() <= 8.0, extent
            # Fragment frame is the first camera: points are in front, within sensor range + sweep.
            depth = f.points[:, 2]
            assert np.percentile(depth, 1) > 0.2 and np.percentile(depth, 99) < 4.6
            # 1 cm voxel downsampling: no two points share a voxel.
            keys = np.floor(f.points.astype(np.float64) / syn.VOXEL_SIZE).astype(np.int64)
            assert len(np.unique(keys, axis=0)) >= 0.999 * len(keys)


def test_world_points_inside_room(scenes: dict[int, list[Fragment]]) -> None:
    for seed, frags in scenes.items():
        lx, ly, lz = syn.make_scene(seed).room
        for f in frags:
            p = _to_world(f)
            inside = ((p[:, 0] > -0.35) & (p[:, 0] < lx + 0.35) & (p[:, 1] > -0.35) & (p[:, 1] < ly + 0.35)
                      & (p[:, 2] > -0.1) & (p[:, 2] < lz + 0.1))
            assert inside.mean() > 0.98


def test_gt_consistency(scenes: dict[int, list[Fragment]]) -> None:
    frags = scenes[SEEDS[0]]
    src, ref = frags[0], frags[1]
    T = _rel(src, ref)
    via_T = pair_overlap(src.points, ref.points, T)
    via_world = pair_overlap(_to_world(src), _to_world(ref), np.eye(4))
    assert via_T == pytest.approx(via_world, abs=2e-3)
    # The same world point, mapped either way.
    p_ref = src.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(p_ref @ ref.T_frag_to_world[:3, :3].T + ref.T_frag_to_world[:3, 3],
                               _to_world(src), atol=1e-6)
    assert pair_overlap(src.points, src.points, np.eye(4)) == 1.0
    # A wrong transform destroys the overlap.
    T_bad = T.copy()
    T_bad[:3, 3] += 0.5
    assert pair_overlap(src.points, ref.points, T_bad) < 0.5 * max(via_T, 0.02)


def test_sample_pairs_respects_range(scenes: dict[int, list[Fragment]]) -> None:
    seed = SEEDS[1]
    rng = np.random.default_rng(0)
    pairs = sample_pairs(scenes[seed], rng, num_pairs=3, min_overlap=0.3, max_overlap=1.0, scene_seed=seed)
    assert 1 <= len(pairs) <= 3
    for p in pairs:
        assert isinstance(p, FragmentPair) and p.scene_seed == seed
        assert 0.3 <= p.overlap <= 1.0
        assert p.src.dtype == np.float32 and p.ref.dtype == np.float32
        assert p.T_src_to_ref.shape == (4, 4) and p.T_src_to_ref.dtype == np.float64
        assert pair_overlap(p.src, p.ref, p.T_src_to_ref) == pytest.approx(p.overlap)
    # Impossible range: nothing qualifies.
    assert sample_pairs(scenes[seed][:3], rng, num_pairs=2, min_overlap=1.01, max_overlap=2.0) == []


def test_overlap_spread(scenes: dict[int, list[Fragment]]) -> None:
    """Across a few scenes candidate pairs cover both the 10-30 % and the > 30 % bins."""
    overlaps = []
    for frags in scenes.values():
        for i in range(len(frags)):
            for j in range(i + 1, len(frags)):
                overlaps.append(pair_overlap(frags[i].points, frags[j].points, _rel(frags[i], frags[j])))
    ov = np.array(overlaps)
    assert ((ov >= 0.1) & (ov < 0.3)).sum() >= 2, np.round(ov, 2)
    assert (ov >= 0.3).sum() >= 2, np.round(ov, 2)


def test_renderer_matches_brute_force() -> None:
    """Screen-rectangle culling must not change the depth image."""
    seed = SEEDS[0]
    scene = syn.make_scene(seed)
    cam = syn.CameraModel.kinect(8)
    T = make_scene_fragments(seed, 1)[0].T_frag_to_world
    fast = syn.render_depth(scene, cam, T)
    R, o = T[:3, :3], T[:3, 3]
    d = np.ascontiguousarray((cam.ray_grid() @ R.T).reshape(-1, 3).T)
    t = np.full(d.shape[1], np.inf)
    for n, off in zip(scene.plane_normal, scene.plane_offset):
        t = np.minimum(t, syn._hit_plane(o, d, n, off))
    for k in range(len(scene.box_center)):
        t = np.minimum(t, syn._hit_box(o, d, scene.box_center[k], scene.box_rot[k], scene.box_half[k]))
    for k in range(len(scene.cyl_base)):
        t = np.minimum(t, syn._hit_cylinder(o, d, scene.cyl_base[k], scene.cyl_radius[k], scene.cyl_height[k]))
    for k in range(len(scene.ell_center)):
        t = np.minimum(t, syn._hit_ellipsoid(o, d, scene.ell_center[k], scene.ell_rot[k], scene.ell_radii[k]))
    brute = t.reshape(fast.shape)
    in_range = lambda z: np.where(z <= cam.max_depth, z, np.inf)  # noqa: E731
    np.testing.assert_array_equal(in_range(fast), in_range(brute))


def test_primitive_intersections() -> None:
    o = np.zeros(3)
    d = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]).T  # (3, 2): along z, along y
    box = syn._hit_box(o, d, np.array([0.0, 0.0, 2.0]), np.eye(3), np.array([0.5, 0.5, 0.5]))
    np.testing.assert_allclose(box, [1.5, np.inf])
    cyl = syn._hit_cylinder(o, d, np.array([0.0, 2.0, -1.0]), 0.5, 2.0)  # vertical, hit from the side
    np.testing.assert_allclose(cyl, [np.inf, 1.5])
    cap = syn._hit_cylinder(o, d, np.array([0.0, 0.0, 1.0]), 0.5, 2.0)  # hit through the bottom cap
    np.testing.assert_allclose(cap[0], 1.0)
    sph = syn._hit_ellipsoid(o, d, np.array([0.0, 0.0, 3.0]), np.eye(3), np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(sph, [2.0, np.inf])
    pl = syn._hit_plane(o, d, np.array([0.0, 0.0, 1.0]), 2.5)
    np.testing.assert_allclose(pl, [2.5, np.inf])


def test_random_rotation() -> None:
    rng = np.random.default_rng(0)
    Rs = np.stack([random_rotation(rng) for _ in range(200)])
    assert Rs.dtype == np.float64 and Rs.shape == (200, 3, 3)
    np.testing.assert_allclose(Rs @ Rs.transpose(0, 2, 1), np.broadcast_to(np.eye(3), Rs.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rs), 1.0)
    np.testing.assert_array_equal(random_rotation(np.random.default_rng(5)), random_rotation(np.random.default_rng(5)))
    # Uniform on SO(3): E[R] = 0.
    assert np.abs(Rs.mean(axis=0)).max() < 0.15


def test_pair_sampler_bin_weights(tmp_path):
    """--bin-weights: the overlap bins are drawn in the given proportions; zero-weight bins never; bad weights refused."""
    from models.data.dataset import PairSampler

    f = tmp_path / "scene_0.npz"
    pairs = np.array([[0, 1, 0.2], [0, 2, 0.25], [1, 2, 0.5], [0, 3, 0.9]], np.float64)
    np.savez(f, pairs=pairs)
    picked: list[float] = []
    s = PairSampler([f], 0.075, bin_weights=(3.0, 1.0, 0.0))
    s.get = lambda f_i, i, j, ov, rng: picked.append(ov)        # type: ignore[method-assign]
    rng = np.random.default_rng(0)
    for _ in range(4000):
        s.sample(rng)
    low = np.mean([ov < 0.3 for ov in picked])
    assert abs(low - 0.75) < 0.03 and max(picked) < 0.6                     # 3 : 1 : 0
    eq = PairSampler([f], 0.075)
    eq.get = lambda f_i, i, j, ov, rng: picked.append(ov)       # type: ignore[method-assign]
    picked.clear()
    for _ in range(3000):
        eq.sample(rng)
    assert abs(np.mean([ov >= 0.6 for ov in picked]) - 1 / 3) < 0.04        # default: bins equally often
    for bad in [(1.0, 1.0), (-1.0, 1.0, 1.0), (0.0, 0.0, 0.0)]:
        with pytest.raises(ValueError):
            PairSampler([f], 0.075, bin_weights=bad)
    with pytest.raises(ValueError, match="no training pairs"):
        only_empty = PairSampler([f], 0.075, bins=((0.1, 0.3), (0.95, 1.0)), bin_weights=(0.0, 1.0))
        only_empty.sample(rng)
