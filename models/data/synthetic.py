"""Procedural synthetic 3DMatch-like indoor scan fragments (numpy + scipy only).

A scene is a furnished room built from analytic primitives (oriented boxes,
vertical cylinders, ellipsoids/spheres and infinite planes) in a world frame
with z up and the floor at z = 0, all in meters.  Fragments are rendered by
vectorised ray casting from a Kinect-like pinhole camera (OpenCV convention:
x right, y down, z forward), corrupted with a Kinect noise model, fused over a
short hand-held sweep of 3-5 frames, voxel-downsampled to 1 cm and expressed
in the frame of the first camera of the sweep (like 3DMatch fragments).

Public API::

    make_scene_fragments(seed, num_fragments) -> list[Fragment]
    sample_pairs(fragments, rng, num_pairs, min_overlap, max_overlap, scene_seed)
    pair_overlap(src, ref, T_src_to_ref, radius) -> float
    random_rotation(rng) -> (3, 3)
    TRAIN_SEEDS, TEST_SEEDS

Lower-level helpers (``make_scene``, ``render_depth``, ``CameraModel``) are
public too, for previews and debugging.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

__all__ = [
    "TRAIN_SEEDS",
    "TEST_SEEDS",
    "OVERLAP_RADIUS",
    "CameraModel",
    "Fragment",
    "FragmentPair",
    "Scene",
    "make_scene",
    "render_depth",
    "make_scene_fragments",
    "pair_overlap",
    "sample_pairs",
    "random_rotation",
]

TRAIN_SEEDS = range(0, 100_000)
TEST_SEEDS = range(1_000_000, 1_001_000)  # held out: never used for training

OVERLAP_RADIUS = 0.0375  # meters, the 3DMatch overlap threshold
VOXEL_SIZE = 0.01  # meters, fused-fragment downsampling


# --------------------------------------------------------------------------------------
# Public data containers
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Fragment:
    """One fused scan fragment.

    points: (n, 3) float32, meters, in the fragment's own frame (first camera).
    T_frag_to_world: (4, 4) float64, p_world = R @ p_frag + t.
    """

    points: np.ndarray
    T_frag_to_world: np.ndarray


@dataclass(frozen=True)
class FragmentPair:
    """A registration pair with ground truth.

    src: (n, 3) float32; ref: (m, 3) float32.
    T_src_to_ref: (4, 4) float64, p_ref = R @ p_src + t.
    overlap: fraction of src points with a ref neighbour within OVERLAP_RADIUS under the GT.
    """

    src: np.ndarray
    ref: np.ndarray
    T_src_to_ref: np.ndarray
    overlap: float
    scene_seed: int


@dataclass(frozen=True)
class CameraModel:
    """Pinhole depth camera (OpenCV convention), intrinsics in pixels of this resolution."""

    width: int = 160
    height: int = 120
    fx: float = 585.0 / 4
    fy: float = 585.0 / 4
    cx: float = 320.0 / 4
    cy: float = 240.0 / 4
    min_depth: float = 0.4
    max_depth: float = 4.0

    @classmethod
    def kinect(cls, downscale: int = 4) -> "CameraModel":
        """Kinect v1 (640x480, f=585) rendered at 1/downscale resolution."""
        s = float(downscale)
        return cls(640 // downscale, 480 // downscale, 585.0 / s, 585.0 / s, 320.0 / s, 240.0 / s)

    def ray_grid(self) -> np.ndarray:
        """(H, W, 3) float64 camera-frame ray directions with z = 1 (ray parameter = depth)."""
        u = (np.arange(self.width) + 0.5 - self.cx) / self.fx
        v = (np.arange(self.height) + 0.5 - self.cy) / self.fy
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu, vv, np.ones_like(uu)], axis=-1)


@dataclass(frozen=True)
class SensorNoise:
    """Kinect-like depth corruption parameters."""

    sigma0: float = 0.0012
    sigma2: float = 0.0019  # sigma_z = sigma0 + sigma2 * (z - 0.4)^2
    dropout: tuple[float, float] = (0.005, 0.03)  # per-frame random pixel dropout range
    edge_rel_jump: float = 0.04  # discontinuity if |dz| > max(edge_abs_jump, edge_rel_jump * z)
    edge_abs_jump: float = 0.05
    edge_drop: float = 0.35  # probability an edge pixel is dropped
    edge_mix: float = 0.35  # probability an edge pixel becomes a mixed (flying) pixel


# --------------------------------------------------------------------------------------
# Scene representation
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Scene:
    """Primitives of one room, world frame (z up, floor at z = 0), meters.

    boxes: centers (B, 3), rot (B, 3, 3) local->world, half (B, 3) half extents.
    cylinders (vertical, solid, capped): base (C, 3) bottom-centre, radius (C,), height (C,).
    ellipsoids: centers (E, 3), rot (E, 3, 3), radii (E, 3).
    planes: normal (P, 3) unit, offset (P,) with normal . x = offset.
    room: (Lx, Ly, Lz) interior extent, interior = [0, Lx] x [0, Ly] x [0, Lz].
    """

    box_center: np.ndarray
    box_rot: np.ndarray
    box_half: np.ndarray
    cyl_base: np.ndarray
    cyl_radius: np.ndarray
    cyl_height: np.ndarray
    ell_center: np.ndarray
    ell_rot: np.ndarray
    ell_radii: np.ndarray
    plane_normal: np.ndarray
    plane_offset: np.ndarray
    room: tuple[float, float, float]
    # Derived, for culling / free-space tests (finite primitives only, boxes, cyls, ells order).
    corners: np.ndarray = field(repr=False)  # (F, 8, 3) world corners of a bounding box
    aabb_min: np.ndarray = field(repr=False)  # (F, 3)
    aabb_max: np.ndarray = field(repr=False)  # (F, 3)

    @property
    def num_primitives(self) -> int:
        return len(self.corners) + len(self.plane_offset)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_UNIT_CORNERS = np.array(
    [[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0) for sz in (-1.0, 1.0)]
)  # (8, 3)


class _SceneBuilder:
    """Accumulates primitives plus 2D floor occupancy and support surfaces for clutter."""

    def __init__(self, room: tuple[float, float, float]) -> None:
        self.room = room
        self.boxes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.cyls: list[tuple[np.ndarray, float, float]] = []
        self.ells: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.planes: list[tuple[np.ndarray, float]] = []
        self.occupied: list[tuple[float, float, float, float]] = []  # xmin, ymin, xmax, ymax
        # support: (centre (3,) at top surface, half (2,), yaw)
        self.supports: list[tuple[np.ndarray, np.ndarray, float]] = []

    # primitives ---------------------------------------------------------------------
    def box(self, center: ArrayLike, size: ArrayLike, yaw: float = 0.0) -> None:
        """Oriented box, `size` = full extents in its local (yawed) frame."""
        self.boxes.append((np.asarray(center, float), _rot_z(yaw), 0.5 * np.asarray(size, float)))

    def cyl(self, x: float, y: float, z0: float, z1: float, r: float) -> None:
        self.cyls.append((np.array([x, y, z0], float), float(r), float(z1 - z0)))

    def ellipsoid(self, center: ArrayLike, radii: ArrayLike, yaw: float = 0.0) -> None:
        self.ells.append((np.asarray(center, float), _rot_z(yaw), np.asarray(radii, float)))

    def plane(self, normal: ArrayLike, offset: float) -> None:
        n = np.asarray(normal, float)
        self.planes.append((n / np.linalg.norm(n), float(offset)))

    # object-local helpers -------------------------------------------------------------
    def part(self, origin: np.ndarray, yaw: float, local_center: ArrayLike, size: ArrayLike) -> None:
        """Box given in an object frame (origin on the floor, yawed)."""
        c = origin + _rot_z(yaw) @ np.asarray(local_center, float)
        self.box(c, size, yaw)

    def part_cyl(self, origin: np.ndarray, yaw: float, lx: float, ly: float, z0: float, z1: float, r: float) -> None:
        c = origin + _rot_z(yaw) @ np.array([lx, ly, 0.0])
        self.cyl(c[0], c[1], z0, z1, r)

    def part_ell(self, origin: np.ndarray, yaw: float, local_center: ArrayLike, radii: ArrayLike) -> None:
        c = origin + _rot_z(yaw) @ np.asarray(local_center, float)
        self.ellipsoid(c, radii, yaw)

    def support(self, origin: np.ndarray, yaw: float, local_center: ArrayLike, half_xy: ArrayLike) -> None:
        c = origin + _rot_z(yaw) @ np.asarray(local_center, float)
        self.supports.append((c, np.asarray(half_xy, float), yaw))

    # occupancy -------------------------------------------------------------------------
    @staticmethod
    def footprint(x: float, y: float, yaw: float, hx: float, hy: float) -> tuple[float, float, float, float]:
        c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
        ex, ey = c * hx + s * hy, s * hx + c * hy
        return (x - ex, y - ey, x + ex, y + ey)

    def is_free(self, fp: tuple[float, float, float, float], margin: float = 0.05) -> bool:
        lx, ly, _ = self.room
        if fp[0] < -1e-6 or fp[1] < -1e-6 or fp[2] > lx + 1e-6 or fp[3] > ly + 1e-6:
            return False
        for o in self.occupied:
            if fp[0] < o[2] + margin and o[0] < fp[2] + margin and fp[1] < o[3] + margin and o[1] < fp[3] + margin:
                return False
        return True

    def build(self) -> Scene:
        def stack(items: list, k: int, shape: tuple[int, ...]) -> np.ndarray:
            if not items:
                return np.zeros((0,) + shape)
            return np.array([it[k] for it in items], dtype=float).reshape((-1,) + shape)

        bc, br, bh = stack(self.boxes, 0, (3,)), stack(self.boxes, 1, (3, 3)), stack(self.boxes, 2, (3,))
        cb, cr, ch = stack(self.cyls, 0, (3,)), stack(self.cyls, 1, ()), stack(self.cyls, 2, ())
        ec, er, ea = stack(self.ells, 0, (3,)), stack(self.ells, 1, (3, 3)), stack(self.ells, 2, (3,))
        pn, po = stack(self.planes, 0, (3,)), stack(self.planes, 1, ())

        # Oriented corners: c + R @ (s * h) for the 8 sign patterns s.
        box_corners = bc[:, None, :] + np.einsum("bij,bkj->bki", br, _UNIT_CORNERS[None] * bh[:, None, :])
        cyl_lo = cb - np.stack([cr, cr, np.zeros_like(cr)], axis=1)
        cyl_hi = cb + np.stack([cr, cr, ch], axis=1)
        cyl_corners = 0.5 * (cyl_lo + cyl_hi)[:, None, :] + 0.5 * (cyl_hi - cyl_lo)[:, None, :] * _UNIT_CORNERS[None]
        ell_corners = ec[:, None, :] + np.einsum("bij,bkj->bki", er, _UNIT_CORNERS[None] * ea[:, None, :])
        corners = np.concatenate([box_corners, cyl_corners, ell_corners], axis=0)
        return Scene(
            box_center=bc, box_rot=br, box_half=bh,
            cyl_base=cb, cyl_radius=cr, cyl_height=ch,
            ell_center=ec, ell_rot=er, ell_radii=ea,
            plane_normal=pn, plane_offset=po,
            room=self.room,
            corners=corners,
            aabb_min=corners.min(axis=1) if len(corners) else np.zeros((0, 3)),
            aabb_max=corners.max(axis=1) if len(corners) else np.zeros((0, 3)),
        )


# --------------------------------------------------------------------------------------
# Procedural room layout
# --------------------------------------------------------------------------------------

_WALL_YAW = (0.0, np.pi / 2, np.pi, -np.pi / 2)  # object yaw whose local +y points into the room


def _wall_point(room: tuple[float, float, float], w: int, a: float, d: float) -> tuple[float, float]:
    """World xy of along-wall coordinate `a` and depth `d` (d > 0 into the wall, d < 0 into the room)."""
    lx, ly, _ = room
    if w == 0:
        return a, -d
    if w == 1:
        return lx + d, a
    if w == 2:
        return a, ly + d
    return -d, a


def _wall_box(b: _SceneBuilder, w: int, a0: float, a1: float, z0: float, z1: float, d0: float, d1: float) -> None:
    """Axis-aligned box in wall coordinates [a0, a1] x [z0, z1] x [d0, d1]."""
    if a1 - a0 < 1e-3 or z1 - z0 < 1e-3 or d1 - d0 < 1e-4:
        return
    x, y = _wall_point(b.room, w, 0.5 * (a0 + a1), 0.5 * (d0 + d1))
    sa, sd = a1 - a0, d1 - d0
    size = (sa, sd, z1 - z0) if w % 2 == 0 else (sd, sa, z1 - z0)
    b.box((x, y, 0.5 * (z0 + z1)), size)


def _sample_openings(rng: np.random.Generator, length: float, lz: float, want_door: bool) -> list[tuple]:
    """Door / window openings (a0, a1, z0, z1, kind) on one wall, non-overlapping, sorted."""
    n = int(rng.choice([0, 1, 2], p=[0.4, 0.45, 0.15])) + (1 if want_door else 0)
    out: list[tuple] = []
    for k in range(n):
        door = (want_door and k == 0) or rng.random() < 0.3
        if door:
            width, z0, z1 = rng.uniform(0.8, 1.0), 0.0, min(rng.uniform(2.0, 2.15), lz - 0.15)
        else:
            width = rng.uniform(0.6, 1.8)
            z0 = rng.uniform(0.7, 1.0)
            z1 = min(z0 + rng.uniform(0.9, 1.5), lz - 0.2)
        if length - width - 0.6 <= 0:
            continue
        for _ in range(10):
            a0 = rng.uniform(0.3, length - width - 0.3)
            if all(a0 + width + 0.3 < o[0] or o[1] + 0.3 < a0 for o in out):
                out.append((a0, a0 + width, z0, z1, "door" if door else "window"))
                break
    return sorted(out)


def _build_walls(b: _SceneBuilder, rng: np.random.Generator) -> None:
    """Floor/ceiling planes, 4 walls with recessed doors/windows, trims and baseboards."""
    lx, ly, lz = b.room
    b.plane((0.0, 0.0, 1.0), 0.0)
    b.plane((0.0, 0.0, -1.0), -lz)
    th = rng.uniform(0.12, 0.25)
    baseboard = rng.random() < 0.6
    door_wall = int(rng.integers(4))
    for w in range(4):
        length = lx if w % 2 == 0 else ly
        lo, hi = (-th, length + th) if w % 2 == 0 else (0.0, length)  # walls 0/2 close the corners
        openings = _sample_openings(rng, length, lz, want_door=(w == door_wall))
        cursor = lo
        board_start = 0.0
        for a0, a1, z0, z1, kind in openings:
            _wall_box(b, w, cursor, a0, 0.0, lz, 0.0, th)
            _wall_box(b, w, a0, a1, 0.0, z0, 0.0, th)
            _wall_box(b, w, a0, a1, z1, lz, 0.0, th)
            cursor = a1
            trim, prot = rng.uniform(0.04, 0.08), rng.uniform(0.01, 0.03)
            _wall_box(b, w, a0 - trim, a0, z0, z1 + trim, -prot, 0.0)
            _wall_box(b, w, a1, a1 + trim, z0, z1 + trim, -prot, 0.0)
            _wall_box(b, w, a0 - trim, a1 + trim, z1, z1 + trim, -prot, 0.0)
            if kind == "door":
                recess = rng.uniform(0.3, 0.7) * th
                _wall_box(b, w, a0, a1, 0.0, z1, recess, recess + 0.04)  # door leaf
                if baseboard:
                    _wall_box(b, w, board_start, a0 - trim, 0.0, 0.08, -0.015, 0.0)
                board_start = a1 + trim
                x0, y0 = _wall_point(b.room, w, a0 - 0.1, 0.0)
                x1, y1 = _wall_point(b.room, w, a1 + 0.1, -0.9)
                b.occupied.append((min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1)))  # keep clear
            else:
                recess = rng.uniform(0.5, 0.9) * th
                _wall_box(b, w, a0, a1, z0, z1, recess, th + 0.02)  # pane / blind, seen as opaque
                _wall_box(b, w, a0 - trim, a1 + trim, z0 - 0.04, z0, -rng.uniform(0.04, 0.15), 0.0)  # sill
        _wall_box(b, w, cursor, hi, 0.0, lz, 0.0, th)
        if baseboard:
            _wall_box(b, w, board_start, length, 0.0, 0.08, -0.015, 0.0)


def _build_structure(b: _SceneBuilder, rng: np.random.Generator) -> None:
    """L-shape corner block, partition wall, columns."""
    lx, ly, lz = b.room
    if rng.random() < 0.3:  # solid corner block -> L-shaped free space
        bx, by = rng.uniform(0.25, 0.45) * lx, rng.uniform(0.25, 0.45) * ly
        x0 = 0.0 if rng.random() < 0.5 else lx - bx
        y0 = 0.0 if rng.random() < 0.5 else ly - by
        b.box((x0 + bx / 2, y0 + by / 2, lz / 2), (bx, by, lz))
        b.occupied.append((x0, y0, x0 + bx, y0 + by))
    if rng.random() < 0.25:  # partition wall sticking out of a wall
        w = int(rng.integers(4))
        length, depth = (lx, ly) if w % 2 == 0 else (ly, lx)
        a = rng.uniform(0.3, 0.7) * length
        ext = rng.uniform(0.3, 0.6) * depth
        t = rng.uniform(0.08, 0.12)
        h = lz if rng.random() < 0.5 else rng.uniform(1.2, 2.0)
        x0, y0 = _wall_point(b.room, w, a - t / 2, 0.0)
        x1, y1 = _wall_point(b.room, w, a + t / 2, -ext)
        fp = (min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1))
        if b.is_free(fp, margin=0.0):
            b.box(((fp[0] + fp[2]) / 2, (fp[1] + fp[3]) / 2, h / 2), (fp[2] - fp[0], fp[3] - fp[1], h))
            b.occupied.append(fp)
    for _ in range(int(rng.random() < 0.2) + int(rng.random() < 0.1)):  # columns
        r = rng.uniform(0.15, 0.3)
        pose = _place(b, rng, r, r, wall=rng.random() < 0.5)
        if pose is None:
            continue
        o, yaw = pose
        if rng.random() < 0.5:
            b.cyl(o[0], o[1], 0.0, lz, r)
        else:
            b.part(o, yaw, (0, 0, lz / 2), (2 * r, 2 * r, lz))


def _place(b: _SceneBuilder, rng: np.random.Generator, hx: float, hy: float, wall: bool,
           tries: int = 30, occupy: bool = True) -> tuple[np.ndarray, float] | None:
    """Find a free floor pose (origin (3,), yaw) for a footprint of half extents (hx, hy).

    wall=True puts the object's back (local -y) against a wall, facing into the room.
    """
    lx, ly, _ = b.room
    for _ in range(tries):
        if wall:
            w = int(rng.integers(4))
            length = lx if w % 2 == 0 else ly
            if length < 2 * hx + 0.1:
                continue
            a = rng.uniform(hx + 0.02, length - hx - 0.02)
            x, y = _wall_point(b.room, w, a, -(hy + rng.uniform(0.0, 0.04)))
            yaw = _WALL_YAW[w]
        else:
            yaw = rng.uniform(-np.pi, np.pi) if rng.random() < 0.6 else float(rng.integers(4)) * np.pi / 2
            x, y = rng.uniform(0.0, lx), rng.uniform(0.0, ly)
        fp = b.footprint(x, y, yaw, hx, hy)
        if b.is_free(fp):
            if occupy:
                b.occupied.append(fp)
            return np.array([x, y, 0.0]), yaw
    return None


def _place_near(b: _SceneBuilder, o: np.ndarray, yaw: float, local_xy: tuple[float, float], obj_yaw: float,
                hx: float, hy: float) -> np.ndarray | None:
    """Origin for an object placed relative to another (e.g. chair at a table), if free."""
    c = o + _rot_z(yaw) @ np.array([local_xy[0], local_xy[1], 0.0])
    fp = b.footprint(c[0], c[1], obj_yaw, hx, hy)
    if not b.is_free(fp, margin=0.02):
        return None
    b.occupied.append(fp)
    return c


# Furniture: each builder works in an object frame (origin on the floor at the footprint
# centre, local x = width, local +y = front), then registers supports for clutter.


def _legs(b: _SceneBuilder, rng: np.random.Generator, o: np.ndarray, yaw: float,
          hx: float, hy: float, h: float, inset: float) -> None:
    round_legs = rng.random() < 0.4
    s = rng.uniform(0.03, 0.06)
    for sx in (-1, 1):
        for sy in (-1, 1):
            lx_, ly_ = sx * (hx - inset - s / 2), sy * (hy - inset - s / 2)
            if round_legs:
                b.part_cyl(o, yaw, lx_, ly_, 0.0, h, s / 2)
            else:
                b.part(o, yaw, (lx_, ly_, h / 2), (s, s, h))


def _chair(b: _SceneBuilder, rng: np.random.Generator, o: np.ndarray, yaw: float, s: float) -> None:
    hs, t = rng.uniform(0.42, 0.48), 0.04
    if rng.random() < 0.3:  # office chair
        b.part(o, yaw, (0, 0, 0.03), (0.6, 0.05, 0.04))
        b.part(o, yaw + np.pi / 2, (0, 0, 0.03), (0.6, 0.05, 0.04))
        b.part_cyl(o, yaw, 0.0, 0.0, 0.05, hs - 0.05, 0.025)
        b.part(o, yaw, (0, 0, hs - 0.03), (s, s, 0.07))
        b.part(o, yaw, (0, -s / 2 + 0.03, hs + 0.3), (s * 0.95, 0.06, 0.45))
        return
    _legs(b, rng, o, yaw, s / 2, s / 2, hs - t, 0.01)
    b.part(o, yaw, (0, 0, hs - t / 2), (s, s, t))
    hb = rng.uniform(0.35, 0.5)
    post = 0.03
    for sx in (-1, 1):
        b.part(o, yaw, (sx * (s / 2 - post / 2), -s / 2 + post / 2, hs + hb / 2), (post, post, hb))
    rest = rng.uniform(0.12, 0.3)
    b.part(o, yaw, (0, -s / 2 + post / 2, hs + hb - rest / 2), (s, 0.025, rest))


def _table(b: _SceneBuilder, rng: np.random.Generator) -> None:
    w, d, h = rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.0), rng.uniform(0.7, 0.78)
    if rng.random() < 0.25:  # round pedestal table (rotationally symmetric)
        r = rng.uniform(0.35, 0.6)
        pose = _place(b, rng, r, r, wall=False)
        if pose is None:
            return
        o, yaw = pose
        b.cyl(o[0], o[1], h - 0.035, h, r)
        b.cyl(o[0], o[1], 0.02, h - 0.035, rng.uniform(0.03, 0.06))
        b.cyl(o[0], o[1], 0.0, 0.02, rng.uniform(0.2, 0.3))
        b.supports.append((np.array([o[0], o[1], h]), np.array([r * 0.6, r * 0.6]), yaw))
        w = d = 2 * r
    else:
        pose = _place(b, rng, w / 2, d / 2, wall=rng.random() < 0.3)
        if pose is None:
            return
        o, yaw = pose
        tt = rng.uniform(0.025, 0.05)
        b.part(o, yaw, (0, 0, h - tt / 2), (w, d, tt))
        _legs(b, rng, o, yaw, w / 2, d / 2, h - tt, rng.uniform(0.0, 0.08))
        if rng.random() < 0.4:  # apron boards
            b.part(o, yaw, (0, d / 2 - 0.06, h - tt - 0.04), (w - 0.12, 0.02, 0.08))
            b.part(o, yaw, (0, -d / 2 + 0.06, h - tt - 0.04), (w - 0.12, 0.02, 0.08))
        b.support(o, yaw, (0, 0, h), (w / 2 - 0.05, d / 2 - 0.05))
    s = rng.uniform(0.4, 0.5)  # identical chairs around the table: repetitive structure
    for side in rng.permutation(4)[: int(rng.integers(0, 5))]:
        pull = rng.uniform(0.0, 0.25)
        jitter = rng.normal(0.0, 0.15)
        lxy, cyaw = [((0, d / 2 + s / 2 - 0.1 + pull), yaw + np.pi), ((0, -d / 2 - s / 2 + 0.1 - pull), yaw),
                     ((w / 2 + s / 2 - 0.1 + pull, 0), yaw + np.pi / 2),
                     ((-w / 2 - s / 2 + 0.1 - pull, 0), yaw - np.pi / 2)][side]
        c = _place_near(b, o, yaw, lxy, cyaw + jitter, s / 2, s / 2)
        if c is not None:
            _chair(b, rng, c, cyaw + jitter, s)


def _desk(b: _SceneBuilder, rng: np.random.Generator) -> None:
    w, d, h = rng.uniform(1.0, 1.8), rng.uniform(0.6, 0.8), rng.uniform(0.72, 0.76)
    pose = _place(b, rng, w / 2, d / 2, wall=True)
    if pose is None:
        return
    o, yaw = pose
    tt = 0.03
    b.part(o, yaw, (0, 0, h - tt / 2), (w, d, tt))
    if rng.random() < 0.5:  # panel sides
        for sx in (-1, 1):
            b.part(o, yaw, (sx * (w / 2 - 0.015), 0, (h - tt) / 2), (0.03, d, h - tt))
        b.part(o, yaw, (0, -d / 2 + 0.05, h / 2), (w - 0.06, 0.02, h * 0.5))
    else:
        _legs(b, rng, o, yaw, w / 2, d / 2, h - tt, 0.02)
    if rng.random() < 0.5:  # drawer unit with identical drawer fronts
        sx = rng.choice([-1, 1])
        dw = 0.4
        b.part(o, yaw, (sx * (w / 2 - dw / 2 - 0.04), 0, (h - tt) / 2), (dw, d - 0.06, h - tt - 0.02))
        n = int(rng.integers(2, 5))
        fh = (h - tt - 0.06) / n
        for k in range(n):
            b.part(o, yaw, (sx * (w / 2 - dw / 2 - 0.04), d / 2 - 0.02, 0.03 + (k + 0.5) * fh),
                   (dw - 0.02, 0.02, fh - 0.01))
    mw, mh = rng.uniform(0.45, 0.7), rng.uniform(0.3, 0.42)  # monitor
    mx = rng.uniform(-0.2, 0.2) * w
    b.part(o, yaw, (mx, -d / 2 + 0.18, h + 0.005), (0.22, 0.16, 0.01))
    b.part(o, yaw, (mx, -d / 2 + 0.15, h + 0.12), (0.05, 0.03, 0.24))
    b.part(o, yaw, (mx, -d / 2 + 0.18, h + 0.1 + mh / 2), (mw, 0.03, mh))
    b.part(o, yaw, (mx, 0.05, h + 0.012), (0.44, 0.14, 0.024))  # keyboard
    b.support(o, yaw, (0, d / 2 - 0.2, h), (w / 2 - 0.05, 0.15))
    if rng.random() < 0.7:
        s = rng.uniform(0.44, 0.5)
        cyaw = yaw + np.pi + rng.normal(0, 0.3)
        c = _place_near(b, o, yaw, (mx, d / 2 + rng.uniform(0.05, 0.35)), cyaw, s / 2, s / 2)
        if c is not None:
            _chair(b, rng, c, cyaw, s)


def _bookcase(b: _SceneBuilder, rng: np.random.Generator) -> None:
    w, d, h = rng.uniform(0.6, 1.6), rng.uniform(0.25, 0.42), rng.uniform(0.9, 2.2)
    pose = _place(b, rng, w / 2, d / 2, wall=True)
    if pose is None:
        return
    o, yaw = pose
    t = rng.uniform(0.018, 0.03)
    plinth = rng.uniform(0.04, 0.1)
    for sx in (-1, 1):
        b.part(o, yaw, (sx * (w / 2 - t / 2), 0, h / 2), (t, d, h))
    b.part(o, yaw, (0, 0, h - t / 2), (w, d, t))
    b.part(o, yaw, (0, 0, plinth / 2), (w - 2 * t, d - 0.02, plinth))
    b.part(o, yaw, (0, -d / 2 + 0.005, h / 2), (w - 2 * t, 0.01, h))
    n_levels = max(2, int(round((h - plinth) / rng.uniform(0.3, 0.42))))
    lh = (h - plinth - t) / n_levels
    iw = w - 2 * t
    for k in range(n_levels):
        z = plinth + k * lh
        if k > 0:
            b.part(o, yaw, (0, 0.005, z - t / 2), (iw, d - 0.01, t))
        r = rng.random()
        if r < 0.5:  # row of books, sometimes all identical
            same = rng.random() < 0.4
            bw0, bh0, bd0 = rng.uniform(0.03, 0.08), rng.uniform(0.6, 0.9) * (lh - t), rng.uniform(0.6, 0.9) * d
            x = -iw / 2 + rng.uniform(0.0, 0.1)
            x_end = iw / 2 - rng.uniform(0.0, 0.4) * iw
            while x < x_end:
                bw = bw0 if same else rng.uniform(0.03, 0.08)
                bh = bh0 if same else rng.uniform(0.55, 0.95) * (lh - t)
                bd = bd0 if same else rng.uniform(0.6, 0.9) * d
                if x + bw > iw / 2:
                    break
                b.part(o, yaw, (x + bw / 2, d / 2 - bd / 2 - 0.01, z + bh / 2), (bw, bd, bh))
                x += bw + (0.0 if same else rng.uniform(0.0, 0.01))
        elif r < 0.75:  # identical storage boxes
            n = int(rng.integers(2, 5))
            bw = iw / n - 0.02
            bh = rng.uniform(0.5, 0.85) * (lh - t)
            for i in range(n):
                b.part(o, yaw, (-iw / 2 + (i + 0.5) * iw / n, 0.01, z + bh / 2), (bw, d - 0.04, bh))
        elif lh > 0.15:
            b.support(o, yaw, (0, 0, z), (iw / 2 - 0.05, d / 2 - 0.05))
    b.support(o, yaw, (0, 0, h), (w / 2 - 0.05, d / 2 - 0.05))


def _cabinet_row(b: _SceneBuilder, rng: np.random.Generator) -> None:
    n, uw = int(rng.integers(2, 7)), rng.uniform(0.4, 0.6)
    d, h = rng.uniform(0.55, 0.62), rng.uniform(0.85, 0.92)
    w = n * uw
    pose = _place(b, rng, w / 2 + 0.01, d / 2 + 0.02, wall=True)
    if pose is None:
        return
    o, yaw = pose
    kick, top = rng.uniform(0.08, 0.12), rng.uniform(0.03, 0.045)
    b.part(o, yaw, (0, -0.03, kick / 2), (w, d - 0.06, kick))
    b.part(o, yaw, (0, -0.01, kick + (h - top - kick) / 2), (w, d - 0.02, h - top - kick))
    b.part(o, yaw, (0, 0.01, h - top / 2), (w + 0.02, d + 0.02, top))
    fh = h - top - kick - 0.01
    for i in range(n):  # identical door fronts with handles
        x = -w / 2 + (i + 0.5) * uw
        b.part(o, yaw, (x, d / 2 - 0.02 + 0.009, kick + 0.005 + fh / 2), (uw - 0.008, 0.018, fh))
        hx = x + (uw / 2 - 0.05) * (1 if i % 2 else -1)
        b.part(o, yaw, (hx, d / 2 + 0.01, h - top - 0.12), (0.015, 0.02, 0.12))
    b.support(o, yaw, (0, 0, h), (w / 2 - 0.05, d / 2 - 0.1))
    if rng.random() < 0.6:  # wall cabinets above
        z0, hh, dd = rng.uniform(1.4, 1.55), rng.uniform(0.55, 0.75), rng.uniform(0.3, 0.36)
        for i in range(n):
            x = -w / 2 + (i + 0.5) * uw
            b.part(o, yaw, (x, -d / 2 + dd / 2, z0 + hh / 2), (uw - 0.004, dd, hh))
            b.part(o, yaw, (x, -d / 2 + dd + 0.009, z0 + hh / 2), (uw - 0.01, 0.018, hh - 0.01))
    if rng.random() < 0.4:  # tall fridge at one end
        fx = (w / 2 + 0.33) * rng.choice([-1, 1])
        c = _place_near(b, o, yaw, (fx, 0.03), yaw, 0.31, 0.33)
        if c is not None:
            fh_ = rng.uniform(1.6, 2.0)
            b.part(c, yaw, (0, 0, fh_ / 2), (0.62, 0.66, fh_))


def _bed(b: _SceneBuilder, rng: np.random.Generator) -> None:
    w, length = rng.uniform(0.9, 1.8), rng.uniform(1.95, 2.15)
    pose = _place(b, rng, w / 2 + 0.03, length / 2, wall=True)
    if pose is None:
        return
    o, yaw = pose
    fh, mh = rng.uniform(0.2, 0.4), rng.uniform(0.18, 0.26)
    b.part(o, yaw, (0, 0.03, fh / 2), (w, length - 0.06, fh))
    b.part(o, yaw, (0, 0.04, fh + mh / 2), (w - 0.04, length - 0.1, mh))
    b.part(o, yaw, (0, -length / 2 + 0.03, rng.uniform(0.45, 0.6)), (w + 0.06, 0.06, rng.uniform(0.9, 1.2)))
    top = fh + mh
    n_p = 1 if w < 1.2 else 2
    for i in range(n_p):
        px = 0.0 if n_p == 1 else (i - 0.5) * w / 2
        b.part_ell(o, yaw, (px, -length / 2 + 0.3, top + 0.05), (min(0.3, w / 4 - 0.02) if n_p == 2 else 0.3, 0.18, 0.07))
    if rng.random() < 0.7:  # blanket
        b.part(o, yaw, (0, length / 2 - 0.35 * length + 0.04, top + 0.02), (w + 0.02, 0.7 * length, 0.04))
    for sx in (-1, 1):  # nightstands with lamps
        if rng.random() < 0.6:
            c = _place_near(b, o, yaw, (sx * (w / 2 + 0.3), -length / 2 + 0.22), yaw, 0.22, 0.2)
            if c is not None:
                nh = rng.uniform(0.45, 0.6)
                b.part(c, yaw, (0, 0, nh / 2), (0.44, 0.4, nh))
                b.part_cyl(c, yaw, 0.0, 0.0, nh, nh + 0.03, 0.07)
                b.part_cyl(c, yaw, 0.0, 0.0, nh + 0.03, nh + 0.25, 0.012)
                b.part_cyl(c, yaw, 0.0, 0.0, nh + 0.22, nh + 0.4, rng.uniform(0.1, 0.14))


def _sofa(b: _SceneBuilder, rng: np.random.Generator) -> None:
    w, d = rng.uniform(1.4, 2.4), rng.uniform(0.8, 1.0)
    pose = _place(b, rng, w / 2, d / 2, wall=True)
    if pose is None:
        return
    o, yaw = pose
    arm, back, hs = rng.uniform(0.12, 0.25), rng.uniform(0.15, 0.25), rng.uniform(0.38, 0.45)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.part_cyl(o, yaw, sx * (w / 2 - 0.08), sy * (d / 2 - 0.08), 0.0, 0.06, 0.025)
    b.part(o, yaw, (0, 0, 0.06 + (hs - 0.2) / 2), (w, d, hs - 0.2))
    b.part(o, yaw, (0, -d / 2 + back / 2, hs + 0.2), (w, back, 0.4 + 0.1))
    ah = rng.uniform(0.55, 0.7)
    for sx in (-1, 1):
        b.part(o, yaw, (sx * (w / 2 - arm / 2), 0, 0.06 + (ah - 0.06) / 2), (arm, d, ah - 0.06))
    n = 2 if w < 1.9 else 3
    cw = (w - 2 * arm) / n
    for i in range(n):  # identical seat cushions
        b.part(o, yaw, (-w / 2 + arm + (i + 0.5) * cw, back / 2, hs - 0.1), (cw - 0.01, d - back - 0.02, 0.18))
    for _ in range(int(rng.integers(0, 3))):
        b.part_ell(o, yaw, (rng.uniform(-0.5, 0.5) * (w - 2 * arm), -d / 2 + back + 0.1, hs + 0.2),
                   (0.2, 0.07, 0.18))


def _box_row(b: _SceneBuilder, rng: np.random.Generator) -> None:
    n = int(rng.integers(2, 7))
    size = np.array([rng.uniform(0.25, 0.6), rng.uniform(0.25, 0.5), rng.uniform(0.2, 0.5)])
    gap = rng.uniform(0.0, 0.1)
    w = n * size[0] + (n - 1) * gap
    pose = _place(b, rng, w / 2, size[1] / 2, wall=rng.random() < 0.6)
    if pose is None:
        return
    o, yaw = pose
    layers = 2 if rng.random() < 0.3 else 1
    for layer in range(layers):
        for i in range(n - layer):
            x = -w / 2 + size[0] / 2 + i * (size[0] + gap) + layer * (size[0] + gap) / 2
            b.part(o, yaw, (x, 0, size[2] * (layer + 0.5)), size)
    b.support(o, yaw, (0, 0, size[2] * layers), (w / 2 - 0.1, size[1] / 2 - 0.05))


def _small_floor_object(b: _SceneBuilder, rng: np.random.Generator) -> None:
    kind = rng.choice(["bin", "lamp", "rack", "plant", "ball", "bag"])
    r = {"bin": rng.uniform(0.1, 0.2), "lamp": 0.18, "rack": 0.25, "plant": rng.uniform(0.1, 0.2),
         "ball": rng.uniform(0.1, 0.3), "bag": 0.3}[kind]
    pose = _place(b, rng, r, r, wall=rng.random() < 0.5)
    if pose is None:
        return
    o, yaw = pose
    x, y = o[0], o[1]
    if kind == "bin":
        b.cyl(x, y, 0.0, rng.uniform(0.25, 0.5), r)
    elif kind == "lamp":
        hl = rng.uniform(1.3, 1.7)
        b.cyl(x, y, 0.0, 0.025, r * 0.8)
        b.cyl(x, y, 0.025, hl, 0.012)
        if rng.random() < 0.5:
            b.cyl(x, y, hl - 0.05, hl + 0.22, r)
        else:
            b.ellipsoid((x, y, hl + 0.1), (0.15, 0.15, 0.15))
    elif kind == "rack":  # coat rack: pole + knob + hanging blobs
        hl = rng.uniform(1.6, 1.85)
        b.cyl(x, y, 0.0, 0.03, 0.2)
        b.cyl(x, y, 0.03, hl, 0.02)
        b.ellipsoid((x, y, hl + 0.03), (0.04, 0.04, 0.04))
        for k in range(int(rng.integers(0, 3))):
            a = yaw + k * 2.1
            b.ellipsoid((x + 0.14 * np.cos(a), y + 0.14 * np.sin(a), hl - 0.45), (0.18, 0.08, 0.4), a)
    elif kind == "plant":
        hp = rng.uniform(0.2, 0.45)
        b.cyl(x, y, 0.0, hp, r)
        for _ in range(int(rng.integers(1, 4))):
            rr = rng.uniform(0.12, 0.3)
            b.ellipsoid((x + rng.normal(0, 0.07), y + rng.normal(0, 0.07), hp + rr * rng.uniform(0.6, 1.6)),
                        (rr, rr * rng.uniform(0.7, 1.0), rr * rng.uniform(0.8, 1.4)), rng.uniform(-np.pi, np.pi))
    elif kind == "ball":
        b.ellipsoid((x, y, r), (r, r, r))
    else:
        rz = rng.uniform(0.12, 0.25)
        b.ellipsoid((x, y, rz), (0.3, rng.uniform(0.15, 0.25), rz), yaw)


def _tv_unit(b: _SceneBuilder, rng: np.random.Generator) -> None:
    w, d, h = rng.uniform(1.0, 1.8), rng.uniform(0.35, 0.5), rng.uniform(0.35, 0.55)
    pose = _place(b, rng, w / 2, d / 2, wall=True)
    if pose is None:
        return
    o, yaw = pose
    b.part(o, yaw, (0, 0, h / 2), (w, d, h))
    tw = rng.uniform(0.8, min(1.4, w))
    b.part(o, yaw, (0, -0.05, h + 0.01), (0.3, 0.2, 0.02))
    b.part(o, yaw, (0, -0.05, h + 0.02 + 0.05 + tw * 0.28), (tw, 0.05, tw * 0.56))
    b.support(o, yaw, (0, d / 2 - 0.1, h), (w / 2 - 0.05, 0.06))


def _radiator(b: _SceneBuilder, rng: np.random.Generator) -> None:
    n, pitch = int(rng.integers(8, 20)), rng.uniform(0.045, 0.07)
    w = n * pitch
    pose = _place(b, rng, w / 2, 0.06, wall=True)
    if pose is None:
        return
    o, yaw = pose
    z0, hh = rng.uniform(0.12, 0.2), rng.uniform(0.4, 0.6)
    for i in range(n):  # identical fins
        b.part(o, yaw, (-w / 2 + (i + 0.5) * pitch, 0.0, z0 + hh / 2), (0.025, 0.08, hh))


def _wall_shelf(b: _SceneBuilder, rng: np.random.Generator) -> None:
    w, d = rng.uniform(0.6, 1.3), rng.uniform(0.18, 0.3)
    pose = _place(b, rng, w / 2, d / 2, wall=True, occupy=False)
    if pose is None:
        return
    o, yaw = pose
    z = rng.uniform(1.1, 1.6)
    for _ in range(int(rng.integers(1, 4))):
        b.part(o, yaw, (0, 0, z - 0.01), (w, d, 0.02))
        b.support(o, yaw, (0, 0, z), (w / 2 - 0.05, d / 2 - 0.04))
        z += rng.uniform(0.28, 0.4)


def _rug(b: _SceneBuilder, rng: np.random.Generator) -> None:
    lx, ly, _ = b.room
    w, d = rng.uniform(1.0, 0.6 * lx), rng.uniform(1.0, 0.6 * ly)
    x, y = rng.uniform(w / 2, lx - w / 2), rng.uniform(d / 2, ly - d / 2)
    b.box((x, y, 0.006), (w, d, 0.012), rng.normal(0.0, 0.2))


def _ceiling_lights(b: _SceneBuilder, rng: np.random.Generator) -> None:
    lx, ly, lz = b.room
    nx, ny = int(rng.integers(1, 3)), int(rng.integers(1, 3))
    r = rng.uniform(0.12, 0.3)
    for i in range(nx):
        for j in range(ny):
            b.cyl((i + 0.5) * lx / nx, (j + 0.5) * ly / ny, lz - 0.06, lz, r)


def _clutter(b: _SceneBuilder, rng: np.random.Generator) -> None:
    """Small objects (books, boxes, mugs, bottles, balls, lamps) on every support surface."""
    for c, half, yaw in list(b.supports):
        area = 4 * half[0] * half[1]
        if half.min() <= 0.03:
            continue
        for _ in range(min(6, int(rng.poisson(2.0 + 4.0 * area)))):
            lp = np.array([rng.uniform(-half[0], half[0]), rng.uniform(-half[1], half[1]), 0.0])
            p = c + _rot_z(yaw) @ lp
            z = c[2]
            oyaw = yaw + (rng.uniform(-np.pi, np.pi) if rng.random() < 0.5 else 0.0)
            kind = rng.choice(["book", "box", "mug", "bottle", "ball", "blob", "desklamp"],
                              p=[0.25, 0.2, 0.15, 0.15, 0.1, 0.1, 0.05])
            if kind == "book":
                size = np.array([rng.uniform(0.14, 0.3), rng.uniform(0.1, 0.22), rng.uniform(0.015, 0.05)])
                for k in range(int(rng.integers(1, 4))):  # small stack
                    b.box((p[0], p[1], z + size[2] * (k + 0.5)), size, oyaw + rng.normal(0, 0.15))
            elif kind == "box":
                size = rng.uniform(0.05, 0.3, size=3)
                b.box((p[0], p[1], z + size[2] / 2), size, oyaw)
            elif kind == "mug":
                b.cyl(p[0], p[1], z, z + rng.uniform(0.08, 0.12), rng.uniform(0.03, 0.05))
            elif kind == "bottle":
                hb, rb = rng.uniform(0.15, 0.25), rng.uniform(0.03, 0.045)
                b.cyl(p[0], p[1], z, z + hb, rb)
                b.cyl(p[0], p[1], z + hb, z + hb + rng.uniform(0.04, 0.08), rb * 0.4)
            elif kind == "ball":
                r = rng.uniform(0.03, 0.1)
                b.ellipsoid((p[0], p[1], z + r), (r, r, r))
            elif kind == "blob":
                r = rng.uniform(0.04, 0.12, size=3)
                b.ellipsoid((p[0], p[1], z + r[2]), r, oyaw)
            else:
                b.cyl(p[0], p[1], z, z + 0.02, 0.08)
                b.cyl(p[0], p[1], z + 0.02, z + 0.35, 0.01)
                b.ellipsoid((p[0], p[1], z + 0.38), (0.06, 0.06, 0.05))


def _floor_clutter(b: _SceneBuilder, rng: np.random.Generator) -> None:
    """A few small loose objects on the floor (boxes, balls, bags, shoes)."""
    for _ in range(int(rng.integers(1, 6))):
        kind = rng.choice(["box", "ball", "bag", "shoes"])
        r = rng.uniform(0.08, 0.25)
        pose = _place(b, rng, r, r, wall=rng.random() < 0.3, tries=10)
        if pose is None:
            continue
        o, yaw = pose
        if kind == "box":
            size = np.array([2 * r, rng.uniform(0.6, 1.0) * 2 * r, rng.uniform(0.1, 0.4)])
            b.part(o, yaw, (0, 0, size[2] / 2), size)
        elif kind == "ball":
            b.ellipsoid((o[0], o[1], r), (r, r, r))
        elif kind == "bag":
            b.part_ell(o, yaw, (0, 0, 0.8 * r), (r, 0.6 * r, 0.8 * r))
        else:
            for sx in (-1, 1):
                b.part_ell(o, yaw, (sx * 0.06, 0, 0.04), (0.045, 0.13, 0.04))


_ROOM_TYPES: dict[str, list[tuple]] = {
    # (builder, min count, max count) - fillers are added afterwards in proportion to floor area
    "office": [(_desk, 1, 4), (_bookcase, 0, 2), (_table, 0, 1), (_box_row, 0, 1), (_radiator, 0, 1),
               (_wall_shelf, 0, 2)],
    "kitchen": [(_cabinet_row, 1, 2), (_table, 1, 1), (_wall_shelf, 0, 2), (_box_row, 0, 1), (_radiator, 0, 1)],
    "bedroom": [(_bed, 1, 1), (_desk, 0, 1), (_bookcase, 0, 2), (_box_row, 0, 1), (_wall_shelf, 0, 1),
                (_radiator, 0, 1)],
    "living": [(_sofa, 1, 2), (_table, 1, 2), (_tv_unit, 0, 1), (_bookcase, 0, 2), (_radiator, 0, 1),
               (_wall_shelf, 0, 1)],
    "storage": [(_bookcase, 2, 4), (_box_row, 2, 5), (_cabinet_row, 0, 1), (_table, 0, 1)],
}
_FILLERS = (_small_floor_object, _small_floor_object, _small_floor_object, _box_row, _box_row, _bookcase,
            _table, _wall_shelf, _floor_clutter)


def make_scene(seed: int) -> Scene:
    """Deterministic furnished room for `seed` (>= 0). World frame: z up, floor z = 0, meters."""
    rng = np.random.default_rng([int(seed), 0])
    room = (float(rng.uniform(3.0, 7.0)), float(rng.uniform(3.0, 7.0)), float(rng.uniform(2.4, 3.0)))
    b = _SceneBuilder(room)
    _build_walls(b, rng)
    _build_structure(b, rng)
    kind = str(rng.choice(list(_ROOM_TYPES)))
    for builder, lo, hi in _ROOM_TYPES[kind]:
        for _ in range(int(rng.integers(lo, hi + 1))):
            builder(b, rng)
    for _ in range(int(room[0] * room[1] / rng.uniform(2.0, 4.0))):
        _FILLERS[int(rng.integers(len(_FILLERS)))](b, rng)
    if rng.random() < 0.3:
        _rug(b, rng)
    if rng.random() < 0.5:
        _ceiling_lights(b, rng)
    _clutter(b, rng)
    return b.build()


# --------------------------------------------------------------------------------------
# Ray casting (world frame; rays o + t d with d_cam.z = 1, so t is the camera depth)
# --------------------------------------------------------------------------------------


def _hit_box(o: np.ndarray, d: np.ndarray, center: np.ndarray, rot: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Slab test. o: (3,), d: (3, n) -> (n,) entry distance, inf for miss."""
    ol = (o - center) @ rot
    dl = rot.T @ d
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dl
        t1 = (-half - ol)[:, None] * inv
        t2 = (half - ol)[:, None] * inv
    lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
    tnear = np.maximum(np.maximum(lo[0], lo[1]), lo[2])
    tfar = np.minimum(np.minimum(hi[0], hi[1]), hi[2])
    return np.where((tnear <= tfar) & (tnear > 0.0), tnear, np.inf)


def _hit_cylinder(o: np.ndarray, d: np.ndarray, base: np.ndarray, r: float, h: float) -> np.ndarray:
    """Solid capped vertical cylinder. o: (3,), d: (3, n) -> (n,)."""
    ox, oy, oz = o - base
    dx, dy, dz = d[0], d[1], d[2]
    a = dx * dx + dy * dy
    bh = ox * dx + oy * dy  # half of b
    c = ox * ox + oy * oy - r * r
    disc = bh * bh - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-bh - np.sqrt(disc)) / a
        z = oz + t_side * dz
        t_side = np.where((disc >= 0) & (t_side > 0) & (z >= 0) & (z <= h), t_side, np.inf)
        t_cap = np.full(d.shape[1], np.inf)
        for zc in (0.0, h):
            t = (zc - oz) / dz
            px, py = ox + t * dx, oy + t * dy
            t_cap = np.where((t > 0) & (px * px + py * py <= r * r) & (t < t_cap), t, t_cap)
    return np.minimum(t_side, t_cap)


def _hit_ellipsoid(o: np.ndarray, d: np.ndarray, center: np.ndarray, rot: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Ellipsoid via the unit sphere in its scaled local frame. o: (3,), d: (3, n) -> (n,)."""
    ol = ((o - center) @ rot) / radii
    dl = (rot.T @ d) / radii[:, None]
    a = dl[0] * dl[0] + dl[1] * dl[1] + dl[2] * dl[2]
    bh = ol @ dl
    c = ol @ ol - 1.0
    disc = bh * bh - a * c
    with np.errstate(invalid="ignore"):
        t = (-bh - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _hit_plane(o: np.ndarray, d: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Infinite plane normal . x = offset. o: (3,), d: (3, n) -> (n,)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (offset - normal @ o) / (normal @ d)
    return np.where(t > 0, t, np.inf)


_BOX_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1])  # (12, 2)


def _screen_rects(corners_cam: np.ndarray, cam: CameraModel, near: float) -> tuple[np.ndarray, ...]:
    """Pixel rectangles [v0, v1) x [u0, u1) covering each bounding box clipped to near <= z <= max_depth.

    corners_cam: (F, 8, 3) camera-frame corners -> four (F,) int arrays; empty rect = culled.
    The clipped box is the convex hull of its corners inside the slab plus its edges' crossings
    of the two planes, so projecting those points bounds it exactly.
    """
    zf = cam.max_depth
    z = corners_cam[..., 2]
    pts, ok = [corners_cam], [(z >= near) & (z <= zf)]
    p, q = corners_cam[:, _BOX_EDGES[:, 0]], corners_cam[:, _BOX_EDGES[:, 1]]  # (F, 12, 3)
    zp, zq = p[..., 2], q[..., 2]
    for zc in (near, zf):
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (zc - zp) / (zq - zp)
        cross = (s >= 0) & (s <= 1) & (zp != zq)
        pts.append(p + np.where(cross, s, 0.0)[..., None] * (q - p))
        ok.append(cross)
    P, M = np.concatenate(pts, axis=1), np.concatenate(ok, axis=1)  # (F, 32, 3), (F, 32)
    zz = np.where(M, P[..., 2], 1.0)
    u = np.where(M, cam.fx * P[..., 0] / zz + cam.cx, np.nan)
    v = np.where(M, cam.fy * P[..., 1] / zz + cam.cy, np.nan)
    any_ok = M.any(axis=1)
    with np.errstate(invalid="ignore"):
        umin, umax = np.nanmin(np.where(any_ok[:, None], u, 0), axis=1), np.nanmax(np.where(any_ok[:, None], u, -1), axis=1)
        vmin, vmax = np.nanmin(np.where(any_ok[:, None], v, 0), axis=1), np.nanmax(np.where(any_ok[:, None], v, -1), axis=1)
    u0 = np.clip(np.ceil(umin - 0.5), 0, cam.width).astype(int)
    u1 = np.clip(np.floor(umax - 0.5) + 1, 0, cam.width).astype(int)
    v0 = np.clip(np.ceil(vmin - 0.5), 0, cam.height).astype(int)
    v1 = np.clip(np.floor(vmax - 0.5) + 1, 0, cam.height).astype(int)
    u1, v1 = np.where(any_ok, u1, 0), np.where(any_ok, v1, 0)
    return v0, v1, u0, u1


def render_depth(scene: Scene, cam: CameraModel, T_cam_to_world: np.ndarray,
                 rays: np.ndarray | None = None) -> np.ndarray:
    """Noise-free z-depth image (H, W) float64 of the nearest surface, inf where nothing is hit.

    rays: optional (H, W, 3) cam.ray_grid(). Each finite primitive is only tested against the
    rays inside the screen rectangle of its bounding box (clipped to the depth range), so time
    and memory scale with covered pixels, not rays x primitives.
    """
    R, o = T_cam_to_world[:3, :3], T_cam_to_world[:3, 3]
    rays = cam.ray_grid() if rays is None else rays
    dirs = np.ascontiguousarray(np.moveaxis(rays @ R.T, -1, 0))  # (3, H, W) world directions
    depth = np.full((cam.height, cam.width), np.inf)
    flat = dirs.reshape(3, -1)
    for n, off in zip(scene.plane_normal, scene.plane_offset):
        np.minimum(depth, _hit_plane(o, flat, n, off).reshape(depth.shape), out=depth)

    v0, v1, u0, u1 = _screen_rects((scene.corners - o) @ R, cam, near=0.02)
    nb, nc = len(scene.box_center), len(scene.cyl_base)
    for k in np.flatnonzero((u1 > u0) & (v1 > v0)):
        a0, a1, b0, b1 = v0[k], v1[k], u0[k], u1[k]
        d = dirs[:, a0:a1, b0:b1].reshape(3, -1)
        if k < nb:
            t = _hit_box(o, d, scene.box_center[k], scene.box_rot[k], scene.box_half[k])
        elif k < nb + nc:
            j = k - nb
            t = _hit_cylinder(o, d, scene.cyl_base[j], scene.cyl_radius[j], scene.cyl_height[j])
        else:
            j = k - nb - nc
            t = _hit_ellipsoid(o, d, scene.ell_center[j], scene.ell_rot[j], scene.ell_radii[j])
        sub = depth[a0:a1, b0:b1]
        np.minimum(sub, t.reshape(sub.shape), out=sub)
    return depth


def _corrupt_depth(depth: np.ndarray, cam: CameraModel, noise: SensorNoise, rng: np.random.Generator) -> np.ndarray:
    """Kinect-like corruption of a clean depth map (H, W) -> (H, W) with NaN for invalid pixels.

    Mixed / dropped pixels at depth discontinuities, depth-dependent Gaussian noise,
    random dropout, and range limits [min_depth, max_depth].
    """
    z = depth.copy()
    hit = np.isfinite(z)
    far = 10.0 * cam.max_depth
    zc = np.where(hit, z, far)
    p = np.pad(zc, 1, mode="edge")
    nb_far = np.maximum.reduce([p[:-2, 1:-1], p[2:, 1:-1], p[1:-1, :-2], p[1:-1, 2:]])
    edge = hit & (nb_far - zc > np.maximum(noise.edge_abs_jump, noise.edge_rel_jump * zc))
    r = rng.random(z.shape)
    drop = edge & (r < noise.edge_drop)
    mix = edge & ~drop & (r < noise.edge_drop + noise.edge_mix) & (nb_far < far)
    z[mix] += rng.random(int(mix.sum())) * (nb_far[mix] - z[mix])  # flying pixels between fg and bg
    sigma = noise.sigma0 + noise.sigma2 * (np.where(hit, z, 0.0) - 0.4) ** 2
    z = z + rng.standard_normal(z.shape) * sigma
    dropout = rng.random(z.shape) < rng.uniform(*noise.dropout)
    with np.errstate(invalid="ignore"):
        invalid = ~hit | drop | dropout | (z < cam.min_depth) | (z > cam.max_depth)
    z[invalid] = np.nan
    return z


def _voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Mean point per occupied voxel. (n, 3) -> (k, 3), k <= n, ordered by voxel index."""
    if len(points) == 0:
        return points.reshape(0, 3)
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    lin = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inv, counts = np.unique(lin, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.stack([np.bincount(inv, weights=points[:, c], minlength=len(counts)) for c in range(3)], axis=1)
    return out / counts[:, None]


# --------------------------------------------------------------------------------------
# Camera trajectories and fragments
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _ViewParams:
    pos: np.ndarray  # (3,) world camera centre
    yaw: float
    pitch: float  # negative looks down
    roll: float


def _camera_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """(3, 3) camera-to-world rotation, OpenCV camera axes (x right, y down, z forward)."""
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(fwd, right)
    c, s = np.cos(roll), np.sin(roll)
    return np.stack([right, down, fwd], axis=1) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose_matrix(v: _ViewParams) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _camera_rotation(v.yaw, v.pitch, v.roll)
    T[:3, 3] = v.pos
    return T


def _position_free(scene: Scene, p: np.ndarray, margin: float = 0.25, wall_margin: float = 0.3) -> bool:
    lx, ly, _ = scene.room
    if not (wall_margin <= p[0] <= lx - wall_margin and wall_margin <= p[1] <= ly - wall_margin):
        return False
    inside = np.all((p >= scene.aabb_min - margin) & (p <= scene.aabb_max + margin), axis=1)
    return not bool(inside.any())


_PITCH_RANGE = (np.deg2rad(-55.0), np.deg2rad(-3.0))
_MIN_VALID = 0.6  # accepted first frame: >= 60 % valid pixels ...
_MIN_MEDIAN_DEPTH = 1.2  # ... and median depth >= 1.2 m (not staring at a nearby wall)
_MIN_NON_FLOOR = 0.4  # ... and >= 40 % of pixels on something other than the bare floor
_VIEW_ATTEMPTS = 30  # candidate views per fragment (the last 10 are fresh views)


def _propose_view(scene: Scene, rng: np.random.Generator, parent: _ViewParams | None,
                  scale: float) -> _ViewParams:
    """A fresh view (parent None) or a perturbation of `parent` of magnitude `scale` (~0-1.4).

    The overlap with the parent falls roughly linearly from ~0.95 at scale 0 to ~0.2 at scale 1.
    """
    lx, ly, _ = scene.room
    if parent is None:
        pos = np.array([rng.uniform(0.3, lx - 0.3), rng.uniform(0.3, ly - 0.3), rng.uniform(1.0, 2.0)])
        return _ViewParams(pos, rng.uniform(-np.pi, np.pi), rng.uniform(*_PITCH_RANGE), rng.normal(0.0, 0.04))
    ang = rng.uniform(-np.pi, np.pi)
    step = scale * rng.uniform(0.3, 1.8)
    pos = parent.pos + np.array([step * np.cos(ang), step * np.sin(ang), scale * rng.normal(0.0, 0.3)])
    pos[2] = np.clip(pos[2], 1.0, 2.0)
    yaw = parent.yaw + scale * rng.uniform(-1.0, 1.0) * np.deg2rad(110.0)
    pitch = float(np.clip(parent.pitch + scale * rng.normal(0.0, np.deg2rad(15.0)), *_PITCH_RANGE))
    return _ViewParams(pos, yaw, pitch, rng.normal(0.0, 0.04))


def _non_floor_fraction(depth: np.ndarray, T_cam_to_world: np.ndarray, rays: np.ndarray) -> float:
    """Fraction of pixels (H, W) whose nearest hit is not the bare floor plane z = 0."""
    dz = rays @ T_cam_to_world[2, :3]  # (H, W) world z component of each ray
    with np.errstate(divide="ignore"):
        t_floor = np.where(dz < 0, -T_cam_to_world[2, 3] / dz, np.inf)
    return float((depth < t_floor - 1e-6).mean())


def _frame_overlap(depth_a: np.ndarray, T_a: np.ndarray, depth_b: np.ndarray, T_b: np.ndarray,
                   cam: CameraModel, rays: np.ndarray) -> float:
    """Projective estimate of the overlap of clean frame a with frame b (both (H, W) depths).

    Fraction of a's in-range pixels that land inside b's image with a consistent depth.
    """
    ok_a = (depth_a >= cam.min_depth) & (depth_a <= cam.max_depth)
    if not ok_a.any():
        return 0.0
    T = np.linalg.inv(T_b) @ T_a
    q = (rays[ok_a] * depth_a[ok_a][:, None]) @ T[:3, :3].T + T[:3, 3]
    z = q[:, 2]
    zs = np.where(z > 1e-3, z, 1.0)
    iu = np.floor(cam.fx * q[:, 0] / zs + cam.cx).astype(np.int64)
    iv = np.floor(cam.fy * q[:, 1] / zs + cam.cy).astype(np.int64)
    inside = (z > cam.min_depth) & (z < cam.max_depth) & (iu >= 0) & (iu < cam.width) & (iv >= 0) & (iv < cam.height)
    zb = depth_b[iv[inside], iu[inside]]
    hit = np.abs(zb - z[inside]) < OVERLAP_RADIUS + 0.02 * z[inside]
    return float(hit.sum() / ok_a.sum())


def _sweep(view: _ViewParams, rng: np.random.Generator) -> list[np.ndarray]:
    """3-5 camera-to-world poses (4, 4) of a short hand-held sweep starting at `view`."""
    n = int(rng.integers(3, 6))
    pan, tilt = rng.uniform(-1.0, 1.0) * np.deg2rad(5.0), rng.normal(0.0, np.deg2rad(1.5))
    ang, speed = rng.uniform(-np.pi, np.pi), rng.uniform(0.02, 0.08)
    vel = speed * np.array([np.cos(ang), np.sin(ang), rng.normal(0.0, 0.2)])
    poses = []
    for i in range(n):
        jit = rng.normal(0.0, np.deg2rad(0.5), size=3) if i else np.zeros(3)
        pos = view.pos + i * vel + (rng.normal(0.0, 0.005, size=3) if i else 0.0)
        poses.append(_pose_matrix(_ViewParams(pos, view.yaw + i * pan + jit[0], view.pitch + i * tilt + jit[1],
                                              view.roll + jit[2])))
    return poses


def _render_fragment(scene: Scene, cam: CameraModel, rays: np.ndarray, poses: list[np.ndarray],
                     noise: SensorNoise, rng: np.random.Generator,
                     first_depth: np.ndarray | None = None) -> np.ndarray:
    """Fuse noisy frames into the first camera's frame, 1 cm voxel mean. -> (n, 3) float64."""
    T0_inv = np.linalg.inv(poses[0])
    clouds = []
    for i, T in enumerate(poses):
        clean = first_depth if (i == 0 and first_depth is not None) else render_depth(scene, cam, T, rays)
        z = _corrupt_depth(clean, cam, noise, rng)
        ok = np.isfinite(z)
        pc = rays[ok] * z[ok][:, None]
        Tr = T0_inv @ T
        clouds.append(pc @ Tr[:3, :3].T + Tr[:3, 3])
    return _voxel_downsample(np.concatenate(clouds, axis=0), VOXEL_SIZE)


def make_scene_fragments(seed: int, num_fragments: int = 8) -> list[Fragment]:
    """Render `num_fragments` fused fragments of the room of `seed` (deterministic, seed >= 0).

    Fragment 0 (and ~10 % of the others) gets a fresh random view; every other fragment perturbs
    an earlier fragment's view until a projective overlap estimate with it hits a random target:
    40 % in [0.07, 0.25] (fused overlaps come out ~0.05 higher), 60 % in [0.3, 1.0]. Pairs of
    unrelated fragments add low overlaps. The first k fragments do not depend on num_fragments.
    Each Fragment has points (n, 3) float32 in its first camera's frame and T_frag_to_world
    (4, 4) float64.
    """
    scene = make_scene(seed)
    cam = CameraModel.kinect(4)
    rays = cam.ray_grid()
    noise = SensorNoise()
    views: list[_ViewParams] = []
    first: list[tuple[np.ndarray, np.ndarray]] = []  # (clean depth, pose) of each first frame
    out: list[Fragment] = []
    for k in range(num_fragments):
        rng = np.random.default_rng([int(seed), 1, k])
        fresh = k == 0 or rng.random() < 0.1
        parent_idx = k - 1 if rng.random() < 0.5 else int(rng.integers(max(k, 1)))
        target = rng.uniform(0.07, 0.25) if rng.random() < 0.4 else rng.uniform(0.3, 1.0)
        best: tuple[float, _ViewParams, np.ndarray] | None = None
        for attempt in range(_VIEW_ATTEMPTS):
            parent = None if (fresh or attempt >= _VIEW_ATTEMPTS - 10) else views[parent_idx]
            scale = float(np.clip(rng.normal((0.95 - target) / 0.75, 0.25), 0.02, 1.4))
            view = _propose_view(scene, rng, parent, scale)
            if not _position_free(scene, view.pos):
                continue
            T = _pose_matrix(view)
            depth = render_depth(scene, cam, T, rays)
            ok = (depth >= cam.min_depth) & (depth <= cam.max_depth)
            valid = float(ok.mean())
            median = float(np.median(depth[ok])) if valid > 0 else 0.0
            structure = _non_floor_fraction(depth, T, rays)
            good = valid >= _MIN_VALID and median >= _MIN_MEDIAN_DEPTH and structure >= _MIN_NON_FLOOR
            err = 0.0 if parent is None else abs(_frame_overlap(depth, T, *first[parent_idx], cam, rays) - target)
            cost = err + (0.0 if good else 2.0 - valid * min(1.0, median / _MIN_MEDIAN_DEPTH)
                          - min(structure, _MIN_NON_FLOOR))
            if best is None or cost < best[0]:
                best = (cost, view, depth)
            if good and err < 0.05:
                break
        if best is None:  # pathological layout: fall back to the room centre
            lx, ly, _ = scene.room
            view = _ViewParams(np.array([lx / 2, ly / 2, 1.5]), rng.uniform(-np.pi, np.pi), -0.4, 0.0)
            best = (0.0, view, render_depth(scene, cam, _pose_matrix(view), rays))
        _, view, depth = best
        poses = _sweep(view, rng)
        views.append(view)
        first.append((depth, poses[0]))
        pts = _render_fragment(scene, cam, rays, poses, noise, rng, first_depth=depth)
        out.append(Fragment(points=pts.astype(np.float32), T_frag_to_world=poses[0]))
    return out


# --------------------------------------------------------------------------------------
# Overlap and pairs
# --------------------------------------------------------------------------------------


def _transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3) float64, p' = R p + t."""
    return np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def _overlap_with_tree(src: np.ndarray, ref_tree: cKDTree, T_src_to_ref: np.ndarray, radius: float) -> float:
    """Exact overlap; only src points inside ref's bounding box grown by `radius` are queried."""
    if len(src) == 0:
        return 0.0
    p = _transform(src, T_src_to_ref)
    near = np.all((p >= ref_tree.mins - radius) & (p <= ref_tree.maxes + radius), axis=1)
    if not near.any():
        return 0.0
    dist, _ = ref_tree.query(p[near], k=1, distance_upper_bound=radius)
    return float(np.isfinite(dist).sum() / len(src))


def pair_overlap(src: np.ndarray, ref: np.ndarray, T_src_to_ref: np.ndarray,
                 radius: float = OVERLAP_RADIUS) -> float:
    """Fraction of src (n, 3) points with a ref (m, 3) point within `radius` after p -> R p + t."""
    if len(ref) == 0:
        return 0.0
    return _overlap_with_tree(src, cKDTree(np.asarray(ref, dtype=np.float64)), T_src_to_ref, radius)


def sample_pairs(fragments: list[Fragment], rng: np.random.Generator, num_pairs: int,
                 min_overlap: float = 0.1, max_overlap: float = 1.0, scene_seed: int = 0) -> list[FragmentPair]:
    """Pairs (i != j) whose overlap lies in [min_overlap, max_overlap]; may return fewer if none qualify.

    Ordered candidate pairs are visited in random order (from `rng`) and evaluated lazily until
    `num_pairs` distinct qualifying pairs are found. src/ref stay in their fragment frames
    (no random rotation applied); T_src_to_ref = inv(T_ref_to_world) @ T_src_to_world.
    """
    n = len(fragments)
    cands = [(i, j) for i in range(n) for j in range(n) if i != j]
    trees: dict[int, cKDTree] = {}
    pairs: list[FragmentPair] = []
    for c in rng.permutation(len(cands)):
        if len(pairs) >= num_pairs:
            break
        i, j = cands[int(c)]
        src, ref = fragments[i], fragments[j]
        if len(src.points) == 0 or len(ref.points) == 0:
            continue
        T = np.linalg.inv(ref.T_frag_to_world) @ src.T_frag_to_world
        if j not in trees:
            trees[j] = cKDTree(ref.points.astype(np.float64))
        ov = _overlap_with_tree(src.points, trees[j], T, OVERLAP_RADIUS)
        if min_overlap <= ov <= max_overlap:
            pairs.append(FragmentPair(src=src.points, ref=ref.points, T_src_to_ref=T, overlap=ov,
                                      scene_seed=int(scene_seed)))
    return pairs


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) float64 rotation drawn uniformly from SO(3) (normalised Gaussian quaternion)."""
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
