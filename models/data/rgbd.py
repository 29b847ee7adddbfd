"""Procedural textured RGB-D views of indoor scenes plus a fused cloud of the scene (numpy + scipy only).

Image-to-cloud (2D-3D) registration data in the style of 7-Scenes: a query RGB-D frame and a point cloud
of the same room fused from *other* depth frames around it; the task is the query camera's pose
``T_cloud_to_camera`` (p_cam = R p_cloud + t).

Geometry is the furnished room of ``models.data.synthetic.make_scene`` (same seed -> same room). Every
primitive gets a procedural *solid* texture evaluated at the 3-D hit point (in the primitive's rotated
frame, so stripes follow furniture axes and a surface looks the same from every view):

    floor       tiles with grout / staggered planks, or blotchy carpet
    walls       one paint colour with faint large-scale noise (sometimes a low-contrast striped
                wallpaper), plus posters and pictures: framed random-colour rectangles, noise
                "photos" and ruled notices on the inner wall faces
    ceiling     plain off-white with faint noise
    furniture   drawn from a small per-room palette (identical chairs share a look): plain, checker,
                stripes, value-noise blotches, wood rings, tiles

High-frequency pattern detail fades with the pixel footprint (cheap analytic anti-aliasing), so the
texture a pixel sees does not alias differently from view to view. Shading is Lambertian from 1-2
point lights near the ceiling plus ambient (no shadows), then per-image auto exposure with a random
key, white balance, clipping, sRGB-like gamma, a slight Gaussian blur and Gaussian pixel noise.

A sample is rendered like this (``make_rgbd_sample``):

    query view   a plausible hand-held view from ``synthetic._propose_view`` accepted with the rigid
                 generator's checks (>= 60 % valid depth, median depth >= 1.2 m, >= 40 % not bare
                 floor) plus >= 15 % of the image on furniture in >= 4 parts (no bare-wall stares),
                 searched on a coarse 80x60 grid, so the poses do not depend on the output resolution
    cloud views  ``cloud_views`` cameras 0.3-1 m from the query and rotated 10-40 degrees from it. A
                 per-sample overlap target is drawn in [0.3, 0.9]; each of up to 8 attempts lays the
                 cameras out (spread around the query and looking at its centre point for high
                 targets, bunched on one side and looking away for low ones), estimates the fused
                 overlap projectively on the coarse grid and the closest attempt wins
    depth        Kinect-like noise, flying pixels and dropout (``synthetic._corrupt_depth``); the
                 query depth is stored as uint16 millimetres, 0 = invalid
    cloud        the cloud views' noisy depths with the colours of their own rendered images
                 (rendered at the query size, at most 320x240: such a pixel is ~1 cm at 3 m), fused,
                 voxel-averaged to 1 cm and expressed in the frame of the first cloud camera
                 (neither the world nor the query frame)

The RGB image and the depth map are registered (same intrinsics, same pixel grid). ``K`` follows the
OpenCV convention with integer pixel centres: pixel (u, v) back-projects to
((u - cx) / fx * z, (v - cy) / fy * z, z) with cx = W / 2, cy = H / 2, fx = fy = 585 * W / 640.
Use a 4:3 size (640x480, 320x240, 160x120 ...). ``overlap`` is measured exactly: the fraction of
valid query pixels whose back-projected point has a cloud point within 0.0375 m under the GT.

Public API::

    make_rgbd_sample(seed, width=640, height=480, cloud_views=5) -> RGBDSample
    intrinsics(width, height) -> (3, 3)
    backproject(depth_mm, K) -> (points (n, 3), pixels (n, 2) as (v, u))
    TRAIN_SEEDS, TEST_SEEDS

Lower-level helpers (``make_look``, ``render_labels``, ``render_image``, ``camera_for``) are public
too, for previews, tests and debugging.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, fields

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.spatial import cKDTree

from models.data.synthetic import (
    _MIN_MEDIAN_DEPTH,
    _MIN_NON_FLOOR,
    _MIN_VALID,
    _PITCH_RANGE,
    OVERLAP_RADIUS,
    VOXEL_SIZE,
    CameraModel,
    Scene,
    SensorNoise,
    _corrupt_depth,
    _hit_box,
    _hit_cylinder,
    _hit_ellipsoid,
    _hit_plane,
    _non_floor_fraction,
    _pose_matrix,
    _position_free,
    _propose_view,
    _screen_rects,
    _ViewParams,
    make_scene,
    render_depth,
)
from service.pipeline.preprocess import voxel_means

__all__ = [
    "TRAIN_SEEDS",
    "TEST_SEEDS",
    "OVERLAP_RADIUS",
    "RGBDSample",
    "Materials",
    "SceneLook",
    "camera_for",
    "intrinsics",
    "backproject",
    "make_look",
    "render_labels",
    "render_image",
    "make_rgbd_sample",
]

TRAIN_SEEDS = range(0, 100_000)
TEST_SEEDS = range(3_000_000, 3_001_000)  # held out; disjoint from rigid (1e6+) and deforming (2e6+) tests

FOCAL_640 = 585.0  # Kinect v1 focal length in pixels at 640x480
_SEARCH_SIZE = (80, 60)  # resolution of the view search (poses do not depend on the output size)
_CLOUD_ATTEMPTS = 8  # cloud-view sets tried per sample, the one closest to the overlap target wins
_CLOUD_RANGE = (0.3, 1.0)  # m, distance of a cloud camera from the query camera
_CLOUD_ANGLE = (np.deg2rad(10.0), np.deg2rad(40.0))  # rotation of a cloud camera relative to the query
_CLOUD_MIN_VALID = 0.45  # a cloud view must see >= 45 % valid depth
_OVERLAP_TARGET = (0.3, 0.9)
_ESTIMATE_BIAS = 0.03  # the fused noisy cloud overlaps the query ~0.03 more than the coarse estimate says
_MIN_OBJECTS = 0.15  # a query view has >= 15 % of its pixels on furniture / objects ...
_MIN_CLUTTER = 4  # ... and >= 4 object primitives each covering >= 0.5 % of it
_CLOUD_MAX_WIDTH = 320  # cloud frames are rendered at most 320x240: its pixels are ~1 cm at 3 m, the voxel size

# Pattern ids (Materials.pattern)
PLAIN, CHECKER, STRIPES, BLOTCH, WOOD, TILES = range(6)


# --------------------------------------------------------------------------------------
# Data container and camera
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RGBDSample:
    """One image-to-cloud registration sample with ground truth.

    image: (H, W, 3) uint8 RGB.  depth: (H, W) uint16 millimetres, 0 = invalid, registered to image.
    K: (3, 3) float64 intrinsics (OpenCV, integer pixel centres).
    T_cloud_to_camera: (4, 4) float64, p_cam = R @ p_cloud + t.
    cloud: (n, 3) float64 metres in the first cloud camera's frame; cloud_colors: (n, 3) uint8 RGB.
    overlap: fraction of valid query-depth pixels whose back-projected point has a cloud point
    within OVERLAP_RADIUS (0.0375 m) under the ground truth.
    """

    image: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_cloud_to_camera: np.ndarray
    cloud: np.ndarray
    cloud_colors: np.ndarray
    overlap: float
    seed: int


def camera_for(width: int, height: int) -> CameraModel:
    """Kinect-like camera at this resolution (f = 585 at 640 wide), consistent with ``intrinsics``.

    CameraModel casts pixel u through u + 0.5 - cx, so its cx is W/2 + 0.5 for K's cx = W/2.
    """
    f = FOCAL_640 * width / 640.0
    return CameraModel(int(width), int(height), f, f, width / 2.0 + 0.5, height / 2.0 + 0.5)


def intrinsics(width: int, height: int) -> np.ndarray:
    """(3, 3) float64 K for ``camera_for(width, height)``: fx = fy = 585 W / 640, cx = W / 2, cy = H / 2."""
    cam = camera_for(width, height)
    return np.array([[cam.fx, 0.0, cam.cx - 0.5], [0.0, cam.fy, cam.cy - 0.5], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------
# Labelled ray casting (which primitive each pixel sees) and surface normals
# --------------------------------------------------------------------------------------


def _hit_finite(scene: Scene, k: int, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Entry distance of rays o + t d (d: (3, n)) into finite primitive k (boxes, cylinders, ellipsoids)."""
    nb, nc = len(scene.box_center), len(scene.cyl_base)
    if k < nb:
        return _hit_box(o, d, scene.box_center[k], scene.box_rot[k], scene.box_half[k])
    if k < nb + nc:
        j = k - nb
        return _hit_cylinder(o, d, scene.cyl_base[j], scene.cyl_radius[j], scene.cyl_height[j])
    j = k - nb - nc
    return _hit_ellipsoid(o, d, scene.ell_center[j], scene.ell_rot[j], scene.ell_radii[j])


def render_labels(scene: Scene, cam: CameraModel, T_cam_to_world: np.ndarray,
                  rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Clean z-depth (H, W) float64 (identical to ``synthetic.render_depth``) and primitive ids (H, W) int32.

    Ids: boxes, cylinders, ellipsoids in Scene order (as ``scene.corners``), then the planes; -1 = no hit.
    """
    R, o = T_cam_to_world[:3, :3], T_cam_to_world[:3, 3]
    rays = cam.ray_grid() if rays is None else rays
    dirs = np.ascontiguousarray(np.moveaxis(rays @ R.T, -1, 0))  # (3, H, W)
    depth = np.full((cam.height, cam.width), np.inf)
    prim = np.full((cam.height, cam.width), -1, dtype=np.int32)
    nf = len(scene.corners)
    for j, (n, off) in enumerate(zip(scene.plane_normal, scene.plane_offset)):
        t = _hit_plane(o, dirs.reshape(3, -1), n, off).reshape(depth.shape)
        closer = t < depth
        depth[closer], prim[closer] = t[closer], nf + j
    v0, v1, u0, u1 = _screen_rects((scene.corners - o) @ R, cam, near=0.02)
    for k in np.flatnonzero((u1 > u0) & (v1 > v0)):
        win = (slice(v0[k], v1[k]), slice(u0[k], u1[k]))
        sub_depth, sub_prim = depth[win], prim[win]
        t = _hit_finite(scene, int(k), o, dirs[(slice(None),) + win].reshape(3, -1)).reshape(sub_depth.shape)
        closer = t < sub_depth
        sub_depth[closer], sub_prim[closer] = t[closer], k
    return depth, prim


def _prim_rotations(scene: Scene) -> np.ndarray:
    """(N, 3, 3) local->world rotation of every primitive (identity for cylinders and planes)."""
    eye = np.broadcast_to(np.eye(3), (len(scene.cyl_base), 3, 3))
    planes = np.broadcast_to(np.eye(3), (len(scene.plane_offset), 3, 3))
    return np.concatenate([scene.box_rot.reshape(-1, 3, 3), eye, scene.ell_rot.reshape(-1, 3, 3), planes])


def _surface_normals(scene: Scene, prim: np.ndarray, p: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Unit world normals (n, 3) at hit points p (n, 3) of primitives prim (n,), facing the ray d (n, 3)."""
    nb, nc, ne = len(scene.box_center), len(scene.cyl_base), len(scene.ell_center)
    out = np.zeros_like(p)
    m = prim < nb
    if m.any():  # box: the face whose slab the local point is closest to
        k = prim[m]
        q = np.einsum("nji,nj->ni", scene.box_rot[k], p[m] - scene.box_center[k])
        ax = np.argmax(np.abs(q) / scene.box_half[k], axis=1)
        sgn = np.sign(q[np.arange(len(k)), ax])
        out[m] = scene.box_rot[k, :, ax] * sgn[:, None]
    m = (prim >= nb) & (prim < nb + nc)
    if m.any():  # vertical cylinder: side or cap, whichever surface is nearer
        j = prim[m] - nb
        q = p[m] - scene.cyl_base[j]
        rad = np.hypot(q[:, 0], q[:, 1])
        h = scene.cyl_height[j]
        cap = np.minimum(np.abs(q[:, 2]), np.abs(q[:, 2] - h)) < np.abs(rad - scene.cyl_radius[j])
        side = np.stack([q[:, 0], q[:, 1], np.zeros_like(rad)], axis=1) / np.maximum(rad, 1e-9)[:, None]
        top = np.stack([np.zeros_like(rad), np.zeros_like(rad), np.sign(q[:, 2] - h / 2)], axis=1)
        out[m] = np.where(cap[:, None], top, side)
    m = (prim >= nb + nc) & (prim < nb + nc + ne)
    if m.any():  # ellipsoid: gradient of the implicit function
        j = prim[m] - nb - nc
        rot = scene.ell_rot[j]
        q = np.einsum("nji,nj->ni", rot, p[m] - scene.ell_center[j]) / scene.ell_radii[j] ** 2
        out[m] = np.einsum("nij,nj->ni", rot, q)
    m = prim >= nb + nc + ne
    out[m] = scene.plane_normal[prim[m] - nb - nc - ne]
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    flip = np.einsum("ni,ni->n", out, d) > 0
    out[flip] *= -1.0
    return out


# --------------------------------------------------------------------------------------
# Procedural noise
# --------------------------------------------------------------------------------------

_LATTICE = 64  # periodic value-noise lattice (cells per axis)
_NOISE_TABLE = np.random.default_rng(20_240_611).random(_LATTICE ** 3).astype(np.float32)


def _hash01(cells: np.ndarray, salt: np.ndarray | int = 0) -> np.ndarray:
    """Pseudo-random value in [0, 1) per integer lattice cell (n, 3) int64, optionally salted (n,)."""
    c = cells.astype(np.int64)
    h = (c[:, 0] * 73_856_093) ^ (c[:, 1] * 19_349_663) ^ (c[:, 2] * 83_492_791) ^ (np.asarray(salt) * 2_654_435)
    return _NOISE_TABLE[h & (_LATTICE ** 3 - 1)].astype(np.float64)


def _value_noise(q: np.ndarray) -> np.ndarray:
    """Smooth trilinear value noise in [0, 1] at (n, 3) lattice coordinates (one cell = 1 unit)."""
    base = np.floor(q)
    f = q - base
    w = f * f * (3.0 - 2.0 * f)
    i = base.astype(np.int64)
    n = _LATTICE
    x0, y0, z0 = (i[:, 0] & (n - 1)) * n * n, (i[:, 1] & (n - 1)) * n, i[:, 2] & (n - 1)
    x1, y1, z1 = ((i[:, 0] + 1) & (n - 1)) * n * n, ((i[:, 1] + 1) & (n - 1)) * n, (i[:, 2] + 1) & (n - 1)
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]

    def edge(x: np.ndarray, y: np.ndarray) -> np.ndarray:  # lerp along z
        lo = _NOISE_TABLE[x + y + z0]
        return lo + wz * (_NOISE_TABLE[x + y + z1] - lo)

    def face(x: np.ndarray) -> np.ndarray:  # lerp along y
        lo = edge(x, y0)
        return lo + wy * (edge(x, y1) - lo)

    lo = face(x0)
    return lo + wx * (face(x1) - lo)


def _lod(cell: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Contrast kept for a feature of size `cell` seen at pixel `footprint` (both metres): 1 sharp, 0 gone."""
    return np.clip(cell / (2.0 * footprint) - 0.5, 0.0, 1.0)


def _fbm(q: np.ndarray, scale: np.ndarray, footprint: np.ndarray, octaves: int = 3) -> np.ndarray:
    """Fractal value noise in ~[0, 1] with base cell `scale` (n,) metres; octaves below a pixel fade to 0.5.

    Only the points where an octave is still resolved evaluate it.
    """
    total, norm, amp, cell = np.full(len(q), 0.5), 0.0, 1.0, scale
    for k in range(octaves):
        keep = _lod(cell, footprint)
        sel = np.flatnonzero(keep > 0.0)
        if len(sel):
            noise = _value_noise(q[sel] / cell[sel, None] + 17.3 * k)
            total[sel] += amp * keep[sel] * (noise - 0.5)
        norm += amp
        amp *= 0.5
        cell = cell / 2.03
    return 0.5 + (total - 0.5) / norm


# --------------------------------------------------------------------------------------
# Materials, posters and lights ("look" of a scene)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Materials:
    """Per-primitive texture parameters (row = primitive id of ``render_labels``), linear RGB colours.

    pattern: (N,) int (PLAIN ... TILES); color_a, color_b: (N, 3); scale: (N,) metres (pattern period,
    cell or tile size); axis: (N, 3) unit direction in the primitive frame (stripes / wood / planks);
    offset: (N, 3) metres, texture-space shift; grain: (N,) faint-noise amplitude; aspect: (N,) tile
    length / width (1 = square tiles, > 1 = staggered planks).
    """

    pattern: np.ndarray
    color_a: np.ndarray
    color_b: np.ndarray
    scale: np.ndarray
    axis: np.ndarray
    offset: np.ndarray
    grain: np.ndarray
    aspect: np.ndarray

    def rows(self, idx: np.ndarray) -> "Materials":
        return Materials(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})


@dataclass(frozen=True)
class SceneLook:
    """Everything about a scene's appearance that is fixed across views.

    materials: per primitive; wall: (N,) bool, primitives whose inner faces may carry posters;
    posters: (K, 5) float (side 0-3, a0, a1, z0, z1) on the inner wall faces (side 0: y = 0, 1: x = Lx,
    2: y = Ly, 3: x = 0; a = along-wall coordinate x or y); poster_kind: (K,) int (0 photo, 1 blocks,
    2 notice); poster_colors: (K, 4, 3) linear RGB (frame, 3 content colours);
    lights: (L, 3) world positions; light_power: (L,); ambient: irradiance added everywhere.
    """

    materials: Materials
    wall: np.ndarray
    posters: np.ndarray
    poster_kind: np.ndarray
    poster_colors: np.ndarray
    lights: np.ndarray
    light_power: np.ndarray
    ambient: float
    room: tuple[float, float, float]


def _color(rng: np.random.Generator, sat: tuple[float, float], val: tuple[float, float],
           hue: tuple[float, float] = (0.0, 1.0)) -> np.ndarray:
    """Random colour from HSV ranges -> (3,) linear RGB."""
    rgb = colorsys.hsv_to_rgb(rng.uniform(*hue) % 1.0, rng.uniform(*sat), rng.uniform(*val))
    return np.asarray(rgb) ** 2.2


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    """A primitive-frame axis (mostly x, y or z, sometimes slanted), unit (3,)."""
    a = np.eye(3)[int(rng.integers(3))]
    if rng.random() < 0.3:
        a = a + rng.normal(0.0, 0.5, 3)
    return a / np.linalg.norm(a)


def _material(rng: np.random.Generator, pattern: int) -> dict:
    """Parameters of one material with the given pattern (colours in linear RGB)."""
    a = _color(rng, (0.0, 0.8), (0.15, 0.95))
    contrast = rng.uniform(0.25, 0.9)
    b = _color(rng, (0.0, 0.9), (0.1, 0.95)) if rng.random() < 0.5 else a * (1.0 - contrast)
    scale = {PLAIN: (0.1, 0.5), CHECKER: (0.02, 0.15), STRIPES: (0.02, 0.2), BLOTCH: (0.03, 0.3),
             WOOD: (0.008, 0.03), TILES: (0.08, 0.4)}[pattern]
    if pattern == WOOD:
        a = _color(rng, (0.3, 0.7), (0.35, 0.85), hue=(0.04, 0.12))
        b = a * rng.uniform(0.35, 0.7)
    return dict(pattern=pattern, color_a=a, color_b=b, scale=np.exp(rng.uniform(*np.log(scale))),
                axis=_random_axis(rng), offset=rng.uniform(-5.0, 5.0, 3), grain=rng.uniform(0.03, 0.12),
                aspect=1.0)


def _floor_material(rng: np.random.Generator) -> dict:
    kind = rng.choice(["tiles", "planks", "carpet"], p=[0.35, 0.4, 0.25])
    if kind == "carpet":
        m = _material(rng, BLOTCH)
        m.update(scale=rng.uniform(0.02, 0.1), color_b=m["color_a"] * rng.uniform(0.55, 0.85))
        return m
    m = _material(rng, TILES)
    if kind == "planks":
        a = _color(rng, (0.25, 0.7), (0.3, 0.8), hue=(0.03, 0.12))
        m.update(color_a=a, color_b=a * rng.uniform(0.3, 0.6), scale=rng.uniform(0.1, 0.22),
                 aspect=rng.uniform(4.0, 9.0), axis=np.array([1.0, 0.0, 0.0]) if rng.random() < 0.5
                 else np.array([0.0, 1.0, 0.0]), grain=rng.uniform(0.15, 0.3))
    else:
        m.update(scale=rng.uniform(0.2, 0.6), color_b=_color(rng, (0.0, 0.2), (0.2, 0.8)))
    return m


def _wall_material(rng: np.random.Generator) -> dict:
    a = _color(rng, (0.0, 0.35), (0.6, 0.97))
    if rng.random() < 0.2:  # low-contrast striped wallpaper
        vertical = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)  # varies along both wall directions
        return _material(rng, STRIPES) | dict(color_a=a, color_b=a * rng.uniform(0.75, 0.92),
                                              scale=rng.uniform(0.05, 0.25), axis=vertical)
    return _material(rng, PLAIN) | dict(color_a=a, scale=rng.uniform(0.3, 1.0), grain=rng.uniform(0.04, 0.1))


def _classify(scene: Scene) -> np.ndarray:
    """Role per primitive id: 0 object, 1 wall, 2 recessed door/window, 3 floor, 4 ceiling."""
    lx, ly, lz = scene.room
    nf = len(scene.corners)
    role = np.zeros(nf + len(scene.plane_offset), dtype=np.int64)
    lo, hi = scene.aabb_min[: len(scene.box_center)], scene.aabb_max[: len(scene.box_center)]
    # how far a box's inner face lies behind each wall (inf when the box is not behind that wall)
    gaps = np.stack([np.where(hi[:, 1] <= 1e-3, -hi[:, 1], np.inf),
                     np.where(lo[:, 0] >= lx - 1e-3, lo[:, 0] - lx, np.inf),
                     np.where(lo[:, 1] >= ly - 1e-3, lo[:, 1] - ly, np.inf),
                     np.where(hi[:, 0] <= 1e-3, -hi[:, 0], np.inf)], axis=1)
    gap = gaps.min(axis=1)
    full_height = (lo[:, 2] <= 1e-3) & (hi[:, 2] >= lz - 1e-3)
    role[: len(hi)] = np.where(gap <= 2e-3, 1, np.where(np.isfinite(gap), 2, np.where(full_height, 1, 0)))
    up = scene.plane_normal[:, 2] > 0.5
    role[nf:] = np.where(up, 3, 4)
    return role


def _posters(rng: np.random.Generator, room: tuple[float, float, float]) -> tuple[np.ndarray, ...]:
    """(K, 5) rectangles (side, a0, a1, z0, z1), (K,) kinds and (K, 4, 3) colours of posters/pictures."""
    lx, ly, lz = room
    rects, kinds, cols = [], [], []
    for _ in range(int(rng.integers(1, 3 + int((lx + ly) / 2.5)))):
        side = int(rng.integers(4))
        length = lx if side % 2 == 0 else ly
        w, h = rng.uniform(0.3, 1.3), rng.uniform(0.3, 1.0)
        if w > length - 0.4 or h > lz - 1.2:
            continue
        a0, z0 = rng.uniform(0.2, length - w - 0.2), rng.uniform(0.8, lz - h - 0.2)
        rects.append((side, a0, a0 + w, z0, z0 + h))
        kinds.append(int(rng.integers(3)))
        frame = _color(rng, (0.0, 0.3), (0.05, 0.95))
        cols.append([frame] + [_color(rng, (0.3, 1.0), (0.2, 1.0)) for _ in range(3)])
    return (np.array(rects, float).reshape(-1, 5), np.array(kinds, np.int64),
            np.array(cols, float).reshape(-1, 4, 3))


def make_look(scene: Scene, seed: int) -> SceneLook:
    """Deterministic materials, posters and lights for the room of `seed`."""
    rng = np.random.default_rng([int(seed), 10])
    role = _classify(scene)
    palette = [_material(rng, int(rng.choice(6, p=[0.25, 0.1, 0.15, 0.2, 0.25, 0.05])))
               for _ in range(int(rng.integers(4, 9)))]
    shared = {1: _wall_material(rng), 3: _floor_material(rng),
              4: _material(rng, PLAIN) | dict(color_a=_color(rng, (0.0, 0.1), (0.8, 0.97)), grain=0.03)}
    door = _material(rng, int(rng.choice([PLAIN, WOOD])))
    rows = []
    for r in role:
        if r in shared:
            rows.append(shared[int(r)])
        elif r == 2:
            rows.append(door)
        elif rng.random() < 0.75:
            rows.append(palette[int(rng.integers(len(palette)))])
        else:
            rows.append(_material(rng, int(rng.choice(6, p=[0.3, 0.1, 0.15, 0.2, 0.2, 0.05]))))
    cols = {f.name: np.array([m[f.name] for m in rows], dtype=float) for f in fields(Materials)}
    mats = Materials(**(cols | {"pattern": cols["pattern"].astype(np.int64)}))
    posters, kinds, pcols = _posters(rng, scene.room)
    lx, ly, lz = scene.room
    n_lights = int(rng.integers(1, 3))
    lights = np.stack([rng.uniform(0.15, 0.85, n_lights) * lx, rng.uniform(0.15, 0.85, n_lights) * ly,
                       lz - rng.uniform(0.15, 0.6, n_lights)], axis=1)
    power = rng.uniform(0.5, 1.5, n_lights) * (lx * ly / 12.0)
    return SceneLook(mats, role == 1, posters, kinds, pcols, lights, power, float(rng.uniform(0.08, 0.3)),
                     scene.room)


# --------------------------------------------------------------------------------------
# Texture evaluation
# --------------------------------------------------------------------------------------


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a + (b - a) * t[:, None]


def _plane_axes(n_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (n,) of the two primitive-frame axes spanning a face with local normal n_local (n, 3)."""
    k = np.argmax(np.abs(n_local), axis=1)
    return np.where(k == 0, 1, 0), np.where(k == 2, 1, 2)


def _pattern_value(pattern: int, q: np.ndarray, n_local: np.ndarray, m: Materials,
                   foot: np.ndarray) -> np.ndarray:
    """Mix factor t (n,) between color_a (0) and color_b (1) of one pattern, detail below a pixel faded out."""
    s = m.scale
    if pattern == PLAIN:
        return np.zeros(len(q))
    if pattern == CHECKER:
        t = (np.floor(q / s[:, None]).astype(np.int64).sum(axis=1) & 1).astype(float)
        return 0.5 + _lod(s, foot) * (t - 0.5)
    if pattern == STRIPES:
        duty = 0.3 + 0.4 * _hash01(np.floor(m.offset * 100.0))
        phase = np.einsum("ni,ni->n", q, m.axis) / s
        t = (phase - np.floor(phase) < duty).astype(float)
        return duty + _lod(s * np.minimum(duty, 1.0 - duty), foot) * (t - duty)
    if pattern == BLOTCH:
        return np.clip((_fbm(q, s, foot, octaves=3) - 0.5) * 4.0 + 0.5, 0.0, 1.0)
    if pattern == WOOD:
        along = np.einsum("ni,ni->n", q, m.axis)
        radial = np.linalg.norm(q - along[:, None] * m.axis, axis=1)
        ring = radial / s + 3.0 * _value_noise(q / (8.0 * s[:, None]))
        return 0.25 + _lod(s, foot) * ((ring - np.floor(ring)) ** 3 - 0.25)  # E[frac^3] = 1/4
    return _tiles(q, n_local, m, foot)


def _tiles(q: np.ndarray, n_local: np.ndarray, m: Materials, foot: np.ndarray) -> np.ndarray:
    """Tiles / staggered planks (aspect > 1) with grout lines on the face spanned by the axes normal to n_local."""
    i, j = _plane_axes(n_local)
    rows = np.arange(len(q))
    qi, qj = q[rows, i], q[rows, j]
    long_i = np.abs(m.axis[rows, i]) >= np.abs(m.axis[rows, j])  # planks run along the material axis
    planks = m.aspect > 1.0
    su, sv = m.scale * np.where(long_i, m.aspect, 1.0), m.scale * np.where(long_i, 1.0, m.aspect)
    cv = np.floor(qj / sv)
    fu = qi / su + np.where(planks, 0.37 * cv, 0.0)
    cu = np.floor(fu)
    fu, fv = fu - cu, qj / sv - cv
    grout_w = 0.006
    grout = ((np.minimum(fu, 1 - fu) * su < grout_w) | (np.minimum(fv, 1 - fv) * sv < grout_w)).astype(float)
    share = np.clip(2 * grout_w / su + 2 * grout_w / sv, 0.0, 1.0)  # expected grout fraction
    grout = share + _lod(np.full(len(q), 2 * grout_w), foot) * (grout - share)
    jitter = np.where(planks, 0.5, 0.25) * _hash01(np.stack([cu, cv, np.zeros_like(cu)], axis=1))
    jitter = np.where(planks, 0.25, 0.125) + _lod(m.scale, foot) * (jitter - np.where(planks, 0.25, 0.125))
    return grout + (1.0 - grout) * jitter


def _albedo(look: SceneLook, prim: np.ndarray, q: np.ndarray, n_local: np.ndarray, foot: np.ndarray) -> np.ndarray:
    """Linear RGB albedo (n, 3) at texture-space points q (n, 3) of primitives prim (n,)."""
    out = np.zeros((len(prim), 3))
    pattern_of = look.materials.pattern[prim]
    for pattern in np.unique(pattern_of):
        sel = np.flatnonzero(pattern_of == pattern)
        m = look.materials.rows(prim[sel])
        qo = q[sel] + m.offset
        col = _mix(m.color_a, m.color_b, _pattern_value(int(pattern), qo, n_local[sel], m, foot[sel]))
        grain = _fbm(qo * 1.37, np.maximum(m.scale * 0.5, 0.02), foot[sel], octaves=2)
        out[sel] = col * (1.0 + m.grain[:, None] * 2.0 * (grain[:, None] - 0.5))
    return out


def _poster_colors(look: SceneLook, p: np.ndarray, n: np.ndarray, foot: np.ndarray,
                   albedo: np.ndarray) -> np.ndarray:
    """Paint posters over wall pixels (p world (n, 3), n world normals) -> updated albedo (n, 3)."""
    lx, ly, _ = look.room
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    on_side = [(np.abs(y) < 0.01) & (n[:, 1] > 0.7), (np.abs(x - lx) < 0.01) & (n[:, 0] < -0.7),
               (np.abs(y - ly) < 0.01) & (n[:, 1] < -0.7), (np.abs(x) < 0.01) & (n[:, 0] > 0.7)]
    along = [x, y, x, y]
    out = albedo.copy()
    for k, (side, a0, a1, z0, z1) in enumerate(look.posters):
        a = along[int(side)]
        hit = np.flatnonzero(on_side[int(side)] & (a >= a0) & (a <= a1) & (z >= z0) & (z <= z1))
        if len(hit) == 0:
            continue
        u, v = a[hit] - a0, z1 - z[hit]  # metres from the poster's top-left corner
        w, h = a1 - a0, z1 - z0
        cols = look.poster_colors[k]
        border = np.minimum(np.minimum(u, w - u), np.minimum(v, h - v)) < 0.015 + 0.03 * (k % 2)
        kind = look.poster_kind[k]
        if kind == 0:  # "photo": smooth noise through a 3-colour ramp
            q = np.stack([u, v, np.full_like(u, 7.0 * k)], axis=1)
            t = _fbm(q, np.full(len(u), 0.12), foot[hit], octaves=3)
            t = np.clip((t - 0.3) / 0.4, 0.0, 1.0)
            inner = np.where((t < 0.5)[:, None], _mix(cols[1][None], cols[2][None], 2 * t),
                             _mix(cols[2][None], cols[3][None], 2 * t - 1))
        elif kind == 1:  # blocks of colour
            cell = np.stack([np.floor(u / (w / 3.0)), np.floor(v / (h / 4.0)), np.full_like(u, k)], axis=1)
            pick = np.floor(_hash01(cell.astype(np.int64), salt=k) * 3).astype(np.int64) + 1
            inner = cols[pick]
        else:  # notice: pale sheet with ruled dark lines
            line = ((v / 0.03) % 1.0 < 0.3) & (u > 0.08) & (u < w - 0.08) & (v > 0.1)
            keep = _lod(np.full(len(u), 0.01), foot[hit])
            inner = _mix(np.full((len(u), 3), 0.8), np.tile(cols[1] * 0.3, (len(u), 1)), line * keep)
        out[hit] = np.where(border[:, None], cols[0][None], inner)
    return out


# --------------------------------------------------------------------------------------
# Shading and camera response
# --------------------------------------------------------------------------------------


def _irradiance(look: SceneLook, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Lambertian irradiance (n,) from the point lights plus ambient."""
    e = np.full(len(p), look.ambient)
    for pos, power in zip(look.lights, look.light_power):
        v = pos - p
        d2 = np.einsum("ni,ni->n", v, v)
        cos = np.einsum("ni,ni->n", v, n) / np.sqrt(d2)
        e += power * np.maximum(cos, 0.0) / (d2 + 0.5)
    return e


def _camera_response(radiance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Linear radiance (H, W, 3) -> uint8 sRGB-ish image: auto exposure, white balance, gamma, blur, noise."""
    luma = radiance @ np.array([0.2126, 0.7152, 0.0722])
    gain = rng.uniform(0.14, 0.3) / max(float(np.mean(luma)), 1e-6)
    wb = np.exp(rng.normal(0.0, 0.06, 3))
    lin = np.clip(radiance * gain * wb, 0.0, 1.0)
    img = lin ** (1.0 / rng.uniform(2.0, 2.4))
    sigma = rng.uniform(0.3, 0.8)
    img = gaussian_filter(img, sigma=(sigma, sigma, 0.0), mode="nearest")
    img = img + rng.normal(0.0, rng.uniform(1.0, 4.0) / 255.0, img.shape)
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def render_image(scene: Scene, look: SceneLook, cam: CameraModel, T_cam_to_world: np.ndarray,
                 rng: np.random.Generator, rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Textured, shaded RGB view -> (image (H, W, 3) uint8, clean depth (H, W) float64, prim ids (H, W) int32).

    `rng` drives only the camera response (exposure, white balance, gamma, blur, noise).
    """
    rays = cam.ray_grid() if rays is None else rays
    depth, prim = render_labels(scene, cam, T_cam_to_world, rays)
    R, o = T_cam_to_world[:3, :3], T_cam_to_world[:3, 3]
    hit = prim.reshape(-1) >= 0
    ids = prim.reshape(-1)[hit]
    d = (rays.reshape(-1, 3) @ R.T)[hit]
    p = o + d * depth.reshape(-1)[hit][:, None]
    n = _surface_normals(scene, ids, p, d)
    rot = _prim_rotations(scene)[ids]
    q = np.einsum("nji,nj->ni", rot, p)  # texture space: primitive-rotated world coordinates
    n_local = np.einsum("nji,nj->ni", rot, n)
    cos = np.abs(np.einsum("ni,ni->n", n, d)) / np.linalg.norm(d, axis=1)
    foot = depth.reshape(-1)[hit] / cam.fx * np.linalg.norm(d, axis=1) / np.maximum(cos, 0.25)
    albedo = _albedo(look, ids, q, n_local, foot)
    wall = look.wall[ids]
    if wall.any() and len(look.posters):
        albedo[wall] = _poster_colors(look, p[wall], n[wall], foot[wall], albedo[wall])
    radiance = np.full((cam.height * cam.width, 3), 0.02)
    radiance[hit] = albedo * _irradiance(look, p, n)[:, None]
    return _camera_response(radiance.reshape(cam.height, cam.width, 3), rng), depth, prim


# --------------------------------------------------------------------------------------
# Views: query and cloud cameras
# --------------------------------------------------------------------------------------


def _view_shortfall(scene: Scene, cam: CameraModel, rays: np.ndarray, view: _ViewParams,
                    is_object: np.ndarray) -> tuple[float, np.ndarray | None]:
    """How far a query view is from acceptable (0 = accepted) and its clean depth; inf inside furniture.

    The rigid generator's checks (valid depth, median depth, not bare floor) plus >= 15 % of the
    pixels on furniture / objects (`is_object` per primitive id) and >= 4 object parts of >= 0.5 % of the
    image each, so it does not stare at a bare wall or into one big cabinet.
    """
    if not _position_free(scene, view.pos):
        return np.inf, None
    T = _pose_matrix(view)
    depth, prim = render_labels(scene, cam, T, rays)
    ok = (depth >= cam.min_depth) & (depth <= cam.max_depth)
    valid = float(ok.mean())
    median = float(np.median(depth[ok])) if valid > 0 else 0.0
    seen = prim[prim >= 0]
    area = np.bincount(seen[is_object[seen]], minlength=len(is_object)) / prim.size
    clutter = int((area >= 0.005).sum())  # objects covering >= 0.5 % of the image each
    short = (max(0.0, _MIN_VALID - valid) + max(0.0, _MIN_MEDIAN_DEPTH - median) / _MIN_MEDIAN_DEPTH
             + max(0.0, _MIN_NON_FLOOR - _non_floor_fraction(depth, T, rays))
             + max(0.0, _MIN_OBJECTS - float(area.sum())) + 0.05 * max(0, _MIN_CLUTTER - clutter))
    return short, depth


def _query_view(scene: Scene, rng: np.random.Generator, cam: CameraModel,
                rays: np.ndarray) -> tuple[_ViewParams, np.ndarray]:
    """A fresh hand-held view passing ``_view_shortfall`` (best of 30 tries) and its clean depth."""
    is_object = _classify(scene) == 0
    best: tuple[float, _ViewParams, np.ndarray] | None = None
    for _ in range(30):
        view = _propose_view(scene, rng, None, 0.0)
        short, depth = _view_shortfall(scene, cam, rays, view, is_object)
        if depth is not None and (best is None or short < best[0]):
            best = (short, view, depth)
        if short == 0.0:
            break
    if best is None:  # pathological layout: the room centre
        lx, ly, _ = scene.room
        view = _ViewParams(np.array([lx / 2, ly / 2, 1.5]), float(rng.uniform(-np.pi, np.pi)), -0.4, 0.0)
        best = (0.0, view, render_depth(scene, cam, _pose_matrix(view), rays))
    return best[1], best[2]


def _rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Geodesic angle (radians) between two rotations."""
    return float(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0)))


def _look_at(pos: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """Yaw and pitch of a camera at pos looking at target (synthetic._camera_rotation convention)."""
    f = (target - pos) / max(float(np.linalg.norm(target - pos)), 1e-9)
    return float(np.arctan2(f[1], f[0])), float(np.arcsin(np.clip(f[2], -1.0, 1.0)))


@dataclass(frozen=True)
class _CloudPlan:
    """Shared layout of one attempt's cloud cameras (angles in radians)."""

    heading: float  # horizontal direction of the cameras' offset from the query
    spread: float  # std of each camera's own offset direction about `heading`
    converge: float  # 0: keep the query's orientation, 1: look at the query's centre point
    bias: tuple[float, float]  # common (yaw, pitch) look-away


def _plan(rng: np.random.Generator, target: float) -> _CloudPlan:
    """Random layout whose fused overlap tends to `target`: spread out and converging for high targets,
    bunched on one side and looking away for low ones."""
    u = float(np.clip((target - _OVERLAP_TARGET[0]) / (_OVERLAP_TARGET[1] - _OVERLAP_TARGET[0]), 0.0, 1.0))
    mag = np.clip(rng.normal(np.deg2rad(35.0 - 27.0 * u), np.deg2rad(5.0)), 0.0, np.deg2rad(38.0))
    psi = rng.uniform(-np.pi, np.pi)
    return _CloudPlan(heading=float(rng.uniform(-np.pi, np.pi)), spread=0.15 + 0.65 * u,
                      converge=float(np.clip(rng.normal(0.15 + 0.85 * u, 0.2), 0.0, 1.0)),
                      bias=(float(mag * np.cos(psi)), float(0.6 * mag * np.sin(psi))))


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _cloud_view(scene: Scene, rng: np.random.Generator, query: _ViewParams, target: np.ndarray,
                plan: _CloudPlan) -> _ViewParams | None:
    """A free camera 0.3-1 m from the query and rotated 10-40 deg from it, laid out by `plan`; None if
    25 draws fail."""
    R_q = _pose_matrix(query)[:3, :3]
    for _ in range(25):
        ang = plan.heading + rng.normal(0.0, plan.spread)
        dist = rng.uniform(*_CLOUD_RANGE)
        elev = rng.normal(0.0, 0.2)
        pos = query.pos + dist * np.array([np.cos(ang) * np.cos(elev), np.sin(ang) * np.cos(elev), np.sin(elev)])
        if not 0.8 <= pos[2] <= 2.2 or not _position_free(scene, pos, margin=0.15):
            continue
        yaw_t, pitch_t = _look_at(pos, target)
        yaw = query.yaw + plan.converge * _wrap(yaw_t - query.yaw) + plan.bias[0] + rng.normal(0.0, 0.04)
        pitch = query.pitch + plan.converge * (pitch_t - query.pitch) + plan.bias[1] + rng.normal(0.0, 0.03)
        view = _ViewParams(pos, yaw, float(np.clip(pitch, _PITCH_RANGE[0] - 0.1, 0.05)), float(rng.normal(0.0, 0.04)))
        if _CLOUD_ANGLE[0] <= _rotation_angle(R_q, _pose_matrix(view)[:3, :3]) <= _CLOUD_ANGLE[1]:
            return view
    return None


def _seen_in(points_world: np.ndarray, depth: np.ndarray, T_cam_to_world: np.ndarray, cam: CameraModel) -> np.ndarray:
    """(n,) bool: world points that a clean depth map sees in range at a consistent depth."""
    K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
    uvw = (points_world - T_cam_to_world[:3, 3]) @ T_cam_to_world[:3, :3] @ K.T
    z = uvw[:, 2]
    px = np.floor(uvw[:, :2] / np.maximum(z, 1e-3)[:, None]).astype(np.int64)
    inside = (z > cam.min_depth) & (px[:, 0] >= 0) & (px[:, 0] < cam.width) & (px[:, 1] >= 0) & (px[:, 1] < cam.height)
    seen = np.zeros(len(z), dtype=bool)
    zb = depth[px[inside, 1], px[inside, 0]]
    seen[inside] = (zb <= cam.max_depth) & (np.abs(zb - z[inside]) < OVERLAP_RADIUS + 0.02 * z[inside])
    return seen


def _union_overlap(query_pts: np.ndarray, views: list[tuple[np.ndarray, np.ndarray]], cam: CameraModel) -> float:
    """Fraction of the query's world points (n, 3) seen by at least one (clean depth, pose) view."""
    seen = np.zeros(len(query_pts), dtype=bool)
    for depth, T in views:
        seen |= _seen_in(query_pts, depth, T, cam)
    return float(seen.mean()) if len(seen) else 0.0


def _cloud_views(scene: Scene, rng: np.random.Generator, query: _ViewParams, q_depth: np.ndarray,
                 cam: CameraModel, rays: np.ndarray, count: int) -> list[np.ndarray]:
    """`count` camera-to-world poses around the query whose fused view overlaps it near a random target.

    Each attempt draws a layout (``_plan``), renders its views coarsely and estimates the union overlap
    projectively; the attempt closest to the target wins.
    """
    T_q = _pose_matrix(query)
    ok = (q_depth >= cam.min_depth) & (q_depth <= cam.max_depth)
    q_pts = (rays[ok] * q_depth[ok][:, None]) @ T_q[:3, :3].T + T_q[:3, 3]
    reach = float(np.clip(np.median(q_depth[ok]) if ok.any() else 2.0, 1.0, 3.5))
    target_pt = T_q[:3, 3] + T_q[:3, 2] * reach  # the point the query camera looks at
    target = rng.uniform(*_OVERLAP_TARGET)
    best: tuple[float, list[np.ndarray]] | None = None
    for _ in range(_CLOUD_ATTEMPTS):
        plan = _plan(rng, target)
        poses, renders, penalty = [], [], 0.0
        for _ in range(count):
            view = _cloud_view(scene, rng, query, target_pt, plan)
            if view is None:  # no free spot: fall back to a mild perturbation of the query itself
                view = _ViewParams(query.pos.copy(), query.yaw + rng.choice([-1.0, 1.0]) * _CLOUD_ANGLE[0] * 1.2,
                                   query.pitch, query.roll)
                penalty += 0.5
            T = _pose_matrix(view)
            depth = render_depth(scene, cam, T, rays)
            valid = float(((depth >= cam.min_depth) & (depth <= cam.max_depth)).mean())
            penalty += max(0.0, _CLOUD_MIN_VALID - valid)
            poses.append(T)
            renders.append((depth, T))
        estimate = _union_overlap(q_pts, renders, cam) + _ESTIMATE_BIAS
        cost = abs(estimate - target) + 2.0 * max(0.0, _OVERLAP_TARGET[0] - 0.05 - estimate) + penalty
        if best is None or cost < best[0]:
            best = (cost, poses)
        if cost < 0.04:
            break
    assert best is not None
    return best[1]


# --------------------------------------------------------------------------------------
# Fusion and the sample
# --------------------------------------------------------------------------------------


def _fuse_cloud(scene: Scene, look: SceneLook, cam: CameraModel, rays: np.ndarray, poses: list[np.ndarray],
                seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Noisy coloured depth frames fused into the first pose's frame, 1 cm voxel means -> (n, 3), (n, 3) uint8."""
    T0_inv = np.linalg.inv(poses[0])
    pts, cols = [], []
    for i, T in enumerate(poses):
        image, clean, _ = render_image(scene, look, cam, T, np.random.default_rng([seed, 13, i + 1]), rays)
        z = _corrupt_depth(clean, cam, SensorNoise(), np.random.default_rng([seed, 14, i + 1]))
        ok = np.isfinite(z)
        Tr = T0_inv @ T
        pts.append((rays[ok] * z[ok][:, None]) @ Tr[:3, :3].T + Tr[:3, 3])
        cols.append(image[ok].astype(np.float64))
    if not any(len(p) for p in pts):
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    cloud, _, color = voxel_means(np.concatenate(pts), VOXEL_SIZE, np.concatenate(cols))
    return cloud, np.clip(np.round(color), 0, 255).astype(np.uint8)


def backproject(depth_mm: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Valid pixels of a uint16 millimetre depth map -> camera-frame points (n, 3) and their (v, u) (n, 2)."""
    v, u = np.nonzero(depth_mm)
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return pts, np.stack([v, u], axis=1)


def make_rgbd_sample(seed: int, width: int = 640, height: int = 480, cloud_views: int = 5) -> RGBDSample:
    """Query RGB-D frame + coloured cloud fused from `cloud_views` nearby frames for the room of `seed`.

    Deterministic in `seed`; the poses (query and cloud cameras) do not depend on width/height.
    """
    if cloud_views < 1:
        raise ValueError("cloud_views must be >= 1")
    scene = make_scene(seed)
    look = make_look(scene, seed)
    search = camera_for(*_SEARCH_SIZE)
    search_rays = search.ray_grid()
    query, q_depth = _query_view(scene, np.random.default_rng([int(seed), 11]), search, search_rays)
    poses = _cloud_views(scene, np.random.default_rng([int(seed), 12]), query, q_depth, search, search_rays,
                         cloud_views)

    cam = camera_for(width, height)
    rays = cam.ray_grid()
    T_query = _pose_matrix(query)
    image, clean, _ = render_image(scene, look, cam, T_query, np.random.default_rng([int(seed), 13, 0]), rays)
    z = _corrupt_depth(clean, cam, SensorNoise(), np.random.default_rng([int(seed), 14, 0]))
    depth = np.where(np.isfinite(z), np.round(np.nan_to_num(z) * 1000.0), 0).astype(np.uint16)
    shrink = min(1.0, _CLOUD_MAX_WIDTH / width)
    cloud_cam = camera_for(max(1, round(width * shrink)), max(1, round(height * shrink)))
    cloud, colors = _fuse_cloud(scene, look, cloud_cam, cloud_cam.ray_grid(), poses, int(seed))

    K = intrinsics(width, height)
    T_cloud_to_camera = np.linalg.inv(T_query) @ poses[0]
    pts, _ = backproject(depth, K)
    overlap = 0.0
    if len(pts) and len(cloud):
        Ti = np.linalg.inv(T_cloud_to_camera)
        dist, _ = cKDTree(cloud).query(pts @ Ti[:3, :3].T + Ti[:3, 3], distance_upper_bound=OVERLAP_RADIUS)
        overlap = float(np.isfinite(dist).mean())
    return RGBDSample(image=image, depth=depth, K=K, T_cloud_to_camera=T_cloud_to_camera, cloud=cloud,
                      cloud_colors=colors, overlap=overlap, seed=int(seed))
