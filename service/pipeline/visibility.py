"""Camera visibility of a cloud in a depth frame, and the RGB-D slide search built on it (pure NumPy / SciPy).

A pose T_cloud_to_camera puts the cloud in the camera's frame; each cloud point that projects onto a pixel
with a measured depth d is, at its own depth z,

    on     |z - d| <= tau(d)        the camera saw a surface where the cloud has one
    front  z < d - tau(d)           the cloud has a surface where the camera saw through: free space violated
    behind z > d + tau(d)           hidden behind what the camera saw (no evidence either way)

with tau(d) = TAU_M + TAU_REL d (depth noise grows with range). ``visibility_score`` = on - FRONT_WEIGHT
front, counted over the cloud points (a sample of them) that project onto measured pixels.

Why: point-to-plane ICP of a depth frame against a cloud cannot move along a direction the frame's surfaces do
not constrain (a frame of floor and one wall leaves the direction along both free) and stops wherever the
coarse pose put it there: measured on held-out RGB-D views, 3 of the 8 failures of 120 were such slides of
0.2-0.5 m with the rotation right (under 1 deg). The rest of the cloud does constrain it: slid, the cloud's other
surfaces come into view in front of the measured depth, or leave it. ``slide_search`` therefore tries shifts
of the camera along the frame's least-constrained direction and keeps the one the camera's own view supports
best (the caller refines it by ICP and keeps it only if it still scores better).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from service.pipeline.images import Intrinsics
from service.pipeline.pose import apply_transform, rigid_inverse
from service.pipeline.preprocess import knn_indices, pca_frames

F64 = NDArray[np.float64]

TAU_M, TAU_REL = 0.05, 0.02        # on-surface band: 5 cm + 2 % of the depth
FRONT_WEIGHT = 10.0                # a free-space violation outweighs a supported point (any plane on a plane
                                   # supports points; only a wrong pose puts surfaces where the camera saw through)
NEAR_M = 0.1                       # points closer to the camera are ignored
VIS_POINTS = 20_000                # cloud points scored (a fixed sample of those near the view)
SLIDE_STEPS, SLIDE_STEP_M = 20, 0.05   # shifts of -1 .. +1 m
SLIDE_MIN_GAIN = 0.02              # a shift must raise the score by this share of the points scored
SLIDE_MIN_STEPS = 2                # shifts under 10 cm are ICP's business: the score's 5 cm band cannot tell them
                                   # apart, and taking one cost a right answer its precision (3 -> 48 mm, dev view)
NORMAL_K = 12
OVERLAP_M = 0.05                   # frame points with a cloud point this close constrain the slide direction


@dataclass(frozen=True)
class DepthView:
    """A depth frame for visibility tests: depth in metres ((h, w), 0 = no measurement) and its intrinsics."""
    depth_m: F64
    k: Intrinsics

    def pixels(self, pts_cam: F64) -> tuple[F64, F64]:
        """Camera-frame points (n, 3) in front of the camera (z > NEAR_M) -> their (u, v), unrounded."""
        z = pts_cam[:, 2]
        return self.k.fx * pts_cam[:, 0] / z + self.k.cx, self.k.fy * pts_cam[:, 1] / z + self.k.cy

    def lookup(self, pts_cam: F64) -> tuple[F64, F64]:
        """Camera-frame points (n, 3) -> (their z, the measured depth at their pixel) for those that project
        onto a measured pixel in front of the camera."""
        p = pts_cam[pts_cam[:, 2] > NEAR_M]
        z = p[:, 2]
        u, v = (np.round(c).astype(np.int64) for c in self.pixels(p))
        h, w = self.depth_m.shape
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = self.depth_m[v[inside], u[inside]]
        seen = d > 0
        return z[inside][seen], d[seen]


def visibility_counts(view: DepthView, pts_cam: F64) -> tuple[int, int, int]:
    """-> (on, front, projected): counts of camera-frame cloud points (see the module docstring)."""
    z, d = view.lookup(pts_cam)
    tau = TAU_M + TAU_REL * d
    return int((np.abs(z - d) <= tau).sum()), int((z < d - tau).sum()), int(len(d))


def visibility_score(view: DepthView, pts_cam: F64) -> float:
    on, front, _ = visibility_counts(view, pts_cam)
    return float(on - FRONT_WEIGHT * front)


def slide_direction(frame_pts: F64, cloud_cam: F64) -> tuple[F64, float]:
    """The translation a point-to-plane fit of the frame (camera-frame points (n, 3)) onto the cloud (already
    in the camera frame) constrains least: the eigenvector of the smallest eigenvalue of sum(n n^T) over the
    frame's normals where the two overlap -> (unit vector (3,), smallest / largest eigenvalue)."""
    d, _ = cKDTree(cloud_cam).query(frame_pts, k=1, distance_upper_bound=OVERLAP_M)
    pts = frame_pts[np.isfinite(d)]
    if len(pts) < NORMAL_K + 1:
        return np.zeros(3), 1.0
    normals, _ = pca_frames(pts[knn_indices(pts, pts, NORMAL_K)])
    evals, evecs = np.linalg.eigh(normals.T @ normals)                 # ascending
    return evecs[:, 0], float(evals[0] / max(evals[2], 1e-12))


def slide_search(view: DepthView, cloud_cam: F64, direction: F64) -> tuple[float, float, float]:
    """Shifts s of the cloud (camera frame) by s * direction, s = k SLIDE_STEP_M for SLIDE_MIN_STEPS <= |k| <=
    SLIDE_STEPS -> (best s, its score, the score at s = 0); s = 0 unless the best beats it by SLIDE_MIN_GAIN of
    the points scored."""
    k = np.arange(-SLIDE_STEPS, SLIDE_STEPS + 1)
    steps = SLIDE_STEP_M * k
    scores = np.array([visibility_score(view, cloud_cam + s * direction) for s in steps])
    at0 = float(scores[SLIDE_STEPS])
    best = int(np.argmax(np.where(np.abs(k) >= SLIDE_MIN_STEPS, scores, -np.inf)))
    if scores[best] - at0 < SLIDE_MIN_GAIN * len(cloud_cam):
        return 0.0, at0, at0
    return float(steps[best]), float(scores[best]), at0


def view_sample(view: DepthView, cloud_cam: F64, rng_seed: int = 0) -> F64:
    """The cloud points (camera frame) a slide could bring into view: in front of the camera and projecting
    within the image widened by a quarter on each side, at most VIS_POINTS of them (a fixed random sample)."""
    pts = cloud_cam[cloud_cam[:, 2] > NEAR_M]
    h, w = view.depth_m.shape
    u, v = view.pixels(pts)
    pts = pts[(u > -0.25 * w) & (u < 1.25 * w) & (v > -0.25 * h) & (v < 1.25 * h)]
    if len(pts) > VIS_POINTS:
        pts = pts[np.random.default_rng(rng_seed).choice(len(pts), VIS_POINTS, replace=False)]
    return pts


def slide_refine(view: DepthView, frame_pts: F64, cloud: F64, t_cloud_to_camera: F64,
                 refine: Callable[[F64], F64]) -> tuple[F64, float]:
    """The RGB-D answer checked against the camera's own view: frame_pts (n, 3) the back-projected depth (camera
    frame; a 5 cm subsample is plenty), cloud (m, 3) in its frame, ``refine`` the caller's ICP of a
    T_cloud_to_camera -> (T_cloud_to_camera, how far the camera centre moved in metres, 0 when kept).

    The camera is shifted along the frame's least-constrained direction to the best visibility score; that
    pose and the caller's ICP of it are scored again (ICP may slide back along the free direction, which is
    why the unrefined shift is kept as a choice), and the better replaces the answer only if it beats the
    answer's score by SLIDE_MIN_GAIN of the points scored."""
    sample = view_sample(view, apply_transform(t_cloud_to_camera, cloud))
    if len(sample) == 0:
        return t_cloud_to_camera, 0.0
    direction, _ = slide_direction(frame_pts, sample)
    shift, _, at0 = slide_search(view, sample, direction)
    if shift == 0.0:
        return t_cloud_to_camera, 0.0
    shifted = t_cloud_to_camera.copy()
    shifted[:3, 3] += shift * direction
    inv0 = rigid_inverse(t_cloud_to_camera)
    scored = [(visibility_score(view, apply_transform(t @ inv0, sample)), -k, t)   # t @ inv0: old -> new camera
              for k, t in enumerate((refine(shifted), shifted))]                     # frame; a tie keeps the ICP'd
    score, _, moved = max(scored, key=lambda x: x[:2])
    if score - at0 < SLIDE_MIN_GAIN * len(sample):
        return t_cloud_to_camera, 0.0
    centre = lambda t: -t[:3, :3].T @ t[:3, 3]                    # noqa: E731  camera centre in the cloud frame
    return moved, float(np.linalg.norm(centre(moved) - centre(t_cloud_to_camera)))
