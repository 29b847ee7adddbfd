"""bench/rigid_symmetry_probe.py's geometry on a made-up box room (no model)."""
from __future__ import annotations

import numpy as np

from bench.rigid_symmetry_probe import CUBE, manhattan_frame
from tests.conftest import random_rigid


def _box_room(rng: np.random.Generator) -> np.ndarray:
    faces = []
    for axis in range(3):
        for side in (0.0, 1.0):
            p = rng.uniform(0, 1, (3000, 3)) * [4.0, 3.0, 2.5]
            p[:, axis] = side * [4.0, 3.0, 2.5][axis]
            faces.append(p)
    return np.concatenate(faces)


def test_cube_group_has_24_rotations():
    assert len(CUBE) == 24
    assert all(np.allclose(m @ m.T, np.eye(3)) and np.isclose(np.linalg.det(m), 1.0) for m in CUBE)
    assert len({tuple(np.round(m, 6).ravel()) for m in CUBE}) == 24


def test_manhattan_frame_finds_the_walls_of_a_rotated_box():
    rng = np.random.default_rng(0)
    t = random_rigid(rng)
    room = _box_room(rng) @ t[:3, :3].T + t[:3, 3]
    q = manhattan_frame(room)
    m = np.abs(q.T @ t[:3, :3])               # a signed permutation when the axes are the box's
    assert np.allclose(np.sort(m, axis=1)[:, -1], 1.0, atol=1e-3)
