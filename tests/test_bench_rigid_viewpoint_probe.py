"""bench/rigid_viewpoint_probe.py's free-space check without a model: rays from a sensor, and the pick rule."""
from __future__ import annotations

import numpy as np

from bench.rigid_viewpoint_probe import RangeImage, pick, pose_violation


def wall(z: float, n: int = 60) -> np.ndarray:
    """A 4 m x 4 m wall at depth z in front of a sensor at the origin, 1 cm noise-free grid (n x n points)."""
    u, v = np.meshgrid(np.linspace(-2, 2, n), np.linspace(-2, 2, n))
    return np.stack([u.ravel(), v.ravel(), np.full(u.size, z)], 1)


def test_points_in_front_of_what_the_sensor_saw_violate_and_points_behind_do_not():
    img = RangeImage(wall(3.0), np.zeros(3), res=2.0)
    assert img.violation(wall(1.5, 20)[:, :] * [0.5, 0.5, 1.0], tol=0.1) == 1.0     # in the seen free space
    assert img.violation(wall(4.0, 20) * [0.5, 0.5, 1.0], tol=0.1) == 0.0           # hidden behind the wall
    assert img.violation(wall(3.05, 20) * [0.5, 0.5, 1.0], tol=0.1) == 0.0          # on it, within tolerance
    behind_sensor = wall(3.0, 20) * [1, 1, -1]                                       # no ray of the scan went there
    assert img.violation(behind_sensor, tol=0.1) == 0.0


def test_pose_violation_is_the_worse_direction_and_zero_for_the_truth():
    a, b = wall(3.0), wall(2.0)
    eye = np.eye(4)
    ia, ib = RangeImage(a, np.zeros(3), 2.0), RangeImage(b, np.zeros(3), 2.0)
    assert pose_violation(eye, a, a, ia, ia, 0.1) == 0.0
    assert pose_violation(eye, a, b, ia, ib, 0.1) == 1.0       # b lies in front of what a's sensor saw
    shift = np.eye(4)
    shift[2, 3] = -1.0                                         # move a onto b: both scans agree
    assert pose_violation(shift, a, b, ia, ib, 0.1) == 0.0


def test_pick_keeps_a_clean_answer_and_otherwise_takes_the_best_clean_candidate():
    c = {"ok": {"served": [False], "hyps": [True, False], "turns": [False]},
         "conf": {"served": [0.9], "hyps": [0.4, 0.8], "turns": [0.95]}}
    v = {"served": [0.2], "hyps": [0.01, 0.5], "turns": [0.3]}
    assert pick(c, v, 0.05, "conf") is True                       # only the right hypothesis is within tau
    assert pick(c, v, 0.5, "conf") is False                      # everything within tau: the answer kept
    assert pick(c, {**v, "hyps": [0.2, 0.2]}, 0.05, "conf") is False   # nothing within tau: the answer
