"""bench/nonrigid_probes.py's N-ICP on made-up surfaces (no model): it must be able to succeed where it can."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from bench.nonrigid_probes import DeformationGraph, nonrigid_icp, voxel_pick


def _bent_sheet(n: int, rng: np.random.Generator) -> np.ndarray:
    uv = rng.uniform(-0.4, 0.4, (n, 2))
    return np.column_stack([uv, 0.1 * np.sin(3 * uv[:, 0])])


def test_graph_of_a_rigid_motion_reproduces_it():
    rng = np.random.default_rng(0)
    x = _bent_sheet(3000, rng)
    c, s = np.cos(0.3), np.sin(0.3)
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    y = x @ r.T + [0.05, -0.02, 0.1]
    graph, moved = nonrigid_icp(x, y, y, cKDTree(y), {"gates": []})
    assert isinstance(graph, DeformationGraph) and np.abs(moved - y).max() < 1e-6


def test_icp_closes_an_offset_along_the_normal_and_not_a_slide_along_the_surface():
    rng = np.random.default_rng(1)
    x = _bent_sheet(4000, rng)
    ref = x + [0.0, 0.0, 0.03]                         # the target: the same sheet 3 cm up
    _, moved = nonrigid_icp(x, x, ref, cKDTree(ref))   # initial flow zero: 3 cm off along the normal
    assert np.median(np.linalg.norm(moved - ref, axis=1)) < 0.01
    ref = x + [0.03, 0.0, 0.0]                         # the same sheet slid 3 cm along x: a tangential miss
    _, moved = nonrigid_icp(x, x, ref, cKDTree(ref))
    assert np.median(np.linalg.norm(moved - ref, axis=1)) > 0.015


def test_voxel_pick_keeps_one_point_per_voxel():
    pts = np.array([[0.001, 0, 0], [0.002, 0, 0], [0.03, 0, 0], [0.031, 0.0, 0.0]])
    assert voxel_pick(pts, 0.02).tolist() == [0, 2]
