"""service.pipeline.visibility: camera visibility counts, the least-constrained direction of a depth frame and
the slide search, on a scene small enough to reason about (NumPy units, no model)."""
from __future__ import annotations

import numpy as np

from service.pipeline.images import Intrinsics
from service.pipeline.pose import make_transform
from service.pipeline.visibility import (SLIDE_STEP_M, DepthView, slide_direction, slide_refine, visibility_counts,
                                         visibility_score)

W, H, F = 160, 120, 80.0                  # wide view: +-45 degrees across
K = Intrinsics(F, F, W / 2, H / 2)


def corridor(rng: np.random.Generator, pillar: bool) -> np.ndarray:
    """Camera frame (x right, y down, z forward): a floor at y = 1 and a wall at x = 1 running along z, and
    optionally a thin pillar 3 m ahead (too small in the view to constrain z much)."""
    floor = np.c_[rng.uniform(-1.0, 1.0, 40000), np.full(40000, 1.0), rng.uniform(-2.0, 8.0, 40000)]
    wall = np.c_[np.full(40000, 1.0), rng.uniform(-1.0, 1.0, 40000), rng.uniform(-2.0, 8.0, 40000)]
    parts = [floor, wall]
    if pillar:
        parts.append(np.c_[rng.uniform(-0.15, 0.15, 8000), rng.uniform(-0.8, 1.0, 8000), rng.uniform(3.0, 3.2, 8000)])
    return np.concatenate(parts)


def render(points: np.ndarray) -> DepthView:
    """z-buffer of the points -> a DepthView (0 where nothing projects)."""
    z = points[:, 2]
    p = points[z > 0.1]
    u = np.round(F * p[:, 0] / p[:, 2] + W / 2).astype(int)
    v = np.round(F * p[:, 1] / p[:, 2] + H / 2).astype(int)
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    depth = np.full((H, W), np.inf)
    np.minimum.at(depth, (v[ok], u[ok]), p[ok, 2])
    depth[~np.isfinite(depth)] = 0.0
    return DepthView(depth, K)


def frame_points(view: DepthView) -> np.ndarray:
    v, u = np.nonzero(view.depth_m > 0)
    z = view.depth_m[v, u]
    return np.c_[(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z]


def test_counts_on_front_and_behind():
    view = DepthView(np.full((H, W), 2.0), K)            # a wall 2 m ahead fills the view
    on = np.c_[np.zeros(10), np.zeros(10), np.full(10, 2.03)]             # within 5 cm + 2 %
    front = np.c_[np.zeros(4), np.zeros(4), np.full(4, 1.0)]              # where the camera saw through
    behind = np.c_[np.zeros(3), np.zeros(3), np.full(3, 3.0)]             # hidden: no evidence
    outside = np.array([[5.0, 0.0, 2.0], [0.0, 0.0, -1.0]])               # out of the image, behind the camera
    assert visibility_counts(view, np.concatenate([on, front, behind, outside])) == (10, 4, 17)
    assert visibility_score(view, np.concatenate([on, front])) == 10 - 10.0 * 4
    blind = DepthView(np.zeros((H, W)), K)               # no measurement anywhere
    assert visibility_counts(blind, on) == (0, 0, 0)


def test_slide_direction_is_along_the_corridor():
    rng = np.random.default_rng(0)
    cloud = corridor(rng, pillar=False)
    pts = frame_points(render(cloud))[::7]
    d, ratio = slide_direction(pts, cloud)
    assert abs(d[2]) > 0.99 and ratio < 0.01                               # floor and wall leave z free


def test_slide_refine_undoes_a_slide_the_view_rules_out_and_keeps_a_right_answer():
    rng = np.random.default_rng(1)
    cloud = corridor(rng, pillar=True)                                     # cloud frame = true camera frame
    view = render(cloud)
    pts = frame_points(view)[::7]
    identity = lambda t: t                                                 # noqa: E731  ICP stand-in
    kept, moved = slide_refine(view, pts, cloud, np.eye(4), identity)
    assert moved == 0.0 and np.array_equal(kept, np.eye(4))
    slid = make_transform(np.eye(3), np.array([0.0, 0.0, 0.6]))           # the answer: 0.6 m down the corridor:
    assert visibility_counts(view, cloud[-8000:] + slid[:3, 3])[0] == 0   # the pillar's points then lie on nothing
    t, moved = slide_refine(view, pts, cloud, slid, identity)
    assert abs(t[2, 3]) <= SLIDE_STEP_M + 1e-9 and abs(moved - 0.6) <= SLIDE_STEP_M + 1e-9
    np.testing.assert_allclose(t[:3, :3], np.eye(3))
