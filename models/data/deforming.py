"""Procedural 4DMatch-like data: partial depth-camera views of deforming shapes, with GT dense flow.

A *sequence* (one integer seed) is one shape in ``NUM_STATES`` deformation states. Every shape is a dense set
of canonical surface samples (``C`` points); a state is the position of every sample, so the GT flow between
any two states is known per sample. Three families, roughly at the scale of DeformingThings4D (0.7-2 m):

    articulated  quadrupeds and humanoids: an ellipsoid torso and capsule limbs, neck, head and tail, posed by
                 random joint rotations (forward kinematics) and smooth linear-blend skinning
    sheet        cloth-like rectangles: folds about random lines and smooth normal displacement fields
    blob         lumpy ellipsoids under smooth random displacement fields, bending and twist

Every shape carries random small bumps (1-3 cm) so that its surface has local detail to match, as animal
meshes do. A *fragment* is the set of samples visible from one pinhole camera (z-buffer on the dense samples,
1.5 mm depth noise), in that camera's frame (OpenCV: z forward), like a 4DMatch depth scan.

Public API::

    make_sequence(seed) -> Sequence
    make_deform_fragments(seed, num_fragments) -> (Sequence, list[DeformFragment])
    fragment_pair(seq, frags, i, j) -> DeformPair     # src/ref points, GT warped source, overlap
    pairs_in_range(seed, lo, hi, count, rng) -> list[DeformPair]

Splits (disjoint seed ranges, like ``models.data.synthetic``): TRAIN_SEEDS, TEST_SEEDS; the held-out
4DMatch-like split is overlap >= 0.45, 4DLoMatch-like is 0.15-0.45 (the paper's ranges).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import minimum_filter
from scipy.spatial import cKDTree

from models.data.synthetic import random_rotation

TRAIN_SEEDS = range(0, 100_000)
TEST_SEEDS = range(2_000_000, 2_001_000)      # held out; disjoint from the rigid test seeds as well
NUM_STATES = 4
SPACING = 0.006                               # m, canonical sample spacing (about 4 samples per pixel)
PIXEL = 0.012                                 # m, pixel footprint at the object's distance
DEPTH_NOISE = 0.0015                          # m, std along the viewing ray
OVERLAP_RADIUS = 0.02                         # m, a source sample is "overlapping" if its GT position has a
                                              # target point this close (2 voxels of 1 cm)
MATCH_SPLITS = {"4dmatch": (0.45, 1.01), "4dlomatch": (0.15, 0.45)}


@dataclass(frozen=True)
class Sequence:
    seed: int
    kind: str                     # articulated | sheet | blob
    states: np.ndarray            # (S, C, 3) float64 world positions of every canonical sample


@dataclass(frozen=True)
class DeformFragment:
    points: np.ndarray            # (n, 3) float64, camera frame
    canon: np.ndarray             # (n,) int64, canonical sample of each point
    state: int
    T_cam_to_world: np.ndarray    # (4, 4)


@dataclass(frozen=True)
class DeformPair:
    src: np.ndarray               # (n, 3) source points, source camera frame
    ref: np.ndarray               # (m, 3) target points, target camera frame
    src_warped: np.ndarray        # (n, 3) GT position of every source point in the target frame (state of ref)
    overlap: float                # fraction of source points with a target point within OVERLAP_RADIUS
    kind: str
    seed: int
    states: tuple[int, int]

    @property
    def flow(self) -> np.ndarray:
        """GT flow p_i -> its target-frame position (includes the rigid camera motion): (n, 3)."""
        return self.src_warped - self.src


# ------------------------------------------------------------------------------------------ primitives


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to ``axis`` (3,) and to each other."""
    a = axis / np.linalg.norm(axis)
    h = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(a, h)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


@dataclass(frozen=True)
class _Capsule:
    a: np.ndarray
    b: np.ndarray
    r0: float
    r1: float

    def area(self) -> float:
        return float(np.pi * (self.r0 + self.r1) * np.linalg.norm(self.b - self.a) + 2 * np.pi * (self.r0 ** 2 + self.r1 ** 2))

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        ax = self.b - self.a
        length = np.linalg.norm(ax)
        e1, e2 = _frame(ax)
        side = np.pi * (self.r0 + self.r1) * length
        n_side = int(n * side / self.area())
        t = rng.uniform(0, 1, n_side)
        phi = rng.uniform(0, 2 * np.pi, n_side)
        r = self.r0 + (self.r1 - self.r0) * t
        radial = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
        pts = [self.a + t[:, None] * ax + r[:, None] * radial]
        nrm = [radial]
        for c, rr, sgn in ((self.a, self.r0, -1), (self.b, self.r1, 1)):   # end caps: outer hemispheres
            m = max(1, (n - n_side) // 2)
            u = rng.normal(size=(m, 3))
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            u[(u @ ax) * sgn < 0] *= -1
            pts.append(c + rr * u)
            nrm.append(u)
        return np.concatenate(pts), np.concatenate(nrm)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        ax = self.b - self.a
        t = np.clip(((p - self.a) @ ax) / (ax @ ax), 0, 1)
        return np.linalg.norm(p - (self.a + t[:, None] * ax), axis=1) - (self.r0 + (self.r1 - self.r0) * t)


@dataclass(frozen=True)
class _Ellipsoid:
    c: np.ndarray
    rot: np.ndarray               # (3, 3) columns are the axes
    radii: np.ndarray             # (3,)

    def area(self) -> float:
        a, b, c = self.radii
        p = 1.6075
        return float(4 * np.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p))

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        # rejection on the area element: keep u with probability |grad| / max|grad| (uniform on the surface)
        u = rng.normal(size=(3 * n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        g = np.linalg.norm(u / self.radii * self.radii.prod(), axis=1)
        u = u[rng.uniform(0, g.max(), len(u)) < g][:n]
        nrm = (u / self.radii) @ self.rot.T
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        return self.c + (u * self.radii) @ self.rot.T, nrm

    def sdf(self, p: np.ndarray) -> np.ndarray:
        q = ((p - self.c) @ self.rot) / self.radii
        return (np.linalg.norm(q, axis=1) - 1.0) * self.radii.min()


def _sample_union(prims: list, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples on the union's outer surface: -> points (C, 3), normals (C, 3), primitive id (C,)."""
    pts, nrm, ids = [], [], []
    for k, pr in enumerate(prims):
        p, n = pr.sample(max(50, int(pr.area() / SPACING ** 2)), rng)
        inside = np.zeros(len(p), bool)
        for k2, other in enumerate(prims):
            if k2 != k:
                inside |= other.sdf(p) < -0.002
        pts.append(p[~inside])
        nrm.append(n[~inside])
        ids.append(np.full(int((~inside).sum()), k))
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(ids)


def _add_bumps(p: np.ndarray, n: np.ndarray, rng: np.random.Generator, count: int) -> np.ndarray:
    """Small smooth bumps and dents along the normals (local detail): -> (C, 3)."""
    centers = p[rng.integers(len(p), size=count)]
    tree = cKDTree(p)
    out = p.copy()
    for c in centers:
        w = rng.uniform(0.02, 0.06)
        h = rng.uniform(0.008, 0.03) * rng.choice([-1.0, 1.0, 1.0])
        idx = np.asarray(tree.query_ball_point(c, 3 * w), dtype=np.int64)
        if len(idx):
            d2 = ((p[idx] - c) ** 2).sum(1)
            out[idx] += n[idx] * (h * np.exp(-d2 / (2 * w * w)))[:, None]
    return out


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _rbf_field(x: np.ndarray, rng: np.random.Generator, count: int, scale: float, amp: float) -> np.ndarray:
    """Smooth random displacement: sum of Gaussian RBFs with random vector amplitudes: (C, 3) -> (C, 3)."""
    lo, hi = x.min(0), x.max(0)
    centers = rng.uniform(lo, hi, size=(count, 3))
    vec = rng.normal(size=(count, 3)) * amp
    d2 = ((x[:, None, :] - centers[None]) ** 2).sum(-1)                # (C, count)
    return np.exp(-d2 / (2 * scale * scale)) @ vec


# ------------------------------------------------------------------------------------------ families


def _articulated(rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray]]:
    """Quadruped or humanoid; -> rest samples (C, 3) and NUM_STATES posed copies."""
    size = rng.uniform(0.7, 1.8)
    humanoid = rng.random() < 0.4
    prims: list = []
    parent: list[int] = []
    joint: list[np.ndarray] = []
    max_angle: list[float] = []

    def add(pr, par: int, j: np.ndarray, ang: float) -> int:
        prims.append(pr)
        parent.append(par)
        joint.append(np.asarray(j, float))
        max_angle.append(ang)
        return len(prims) - 1

    def limb(start: np.ndarray, direction: np.ndarray, lengths: tuple[float, float], r: float, par: int,
             ang: float) -> None:
        d = direction / np.linalg.norm(direction)
        bend = _axis_angle(_frame(d)[0], rng.uniform(-0.4, 0.4))
        mid = start + d * lengths[0]
        k = add(_Capsule(start, mid, r, r * 0.85), par, start, ang)
        add(_Capsule(mid, mid + bend @ d * lengths[1], r * 0.85, r * 0.6), k, mid, ang)

    if humanoid:
        h = size
        tw, td, th = h * rng.uniform(0.12, 0.18), h * rng.uniform(0.08, 0.12), h * rng.uniform(0.16, 0.22)
        hip = np.array([0, 0, h * 0.5])
        torso = add(_Ellipsoid(hip + [0, 0, th], np.eye(3), np.array([tw, td, th])), -1, hip, 0.0)
        neck = hip + [0, 0, 2 * th]
        hr = h * rng.uniform(0.055, 0.075)
        n_id = add(_Capsule(neck - [0, 0, 0.02], neck + [0, 0, hr * 0.8], hr * 0.45, hr * 0.45), torso, neck, 0.5)
        add(_Ellipsoid(neck + [0, 0, hr * 1.6], np.eye(3), np.array([hr * 0.85, hr, hr * 1.1])), n_id, neck, 0.0)
        limb_r = h * rng.uniform(0.03, 0.045)
        for s in (-1, 1):
            limb(hip + [s * tw * 0.55, 0, th * 0.2], np.array([s * 0.1, 0, -1.0]), (h * 0.24, h * 0.24),
                 limb_r * 1.3, torso, 0.9)
            limb(neck + [s * tw * 1.05, 0, -0.03], np.array([s * 1.0, 0, -rng.uniform(0.3, 2.0)]),
                 (h * 0.16, h * 0.16), limb_r, torso, 1.2)
    else:
        length = size
        tl, tw, th = length * rng.uniform(0.22, 0.3), length * rng.uniform(0.09, 0.14), length * rng.uniform(0.1, 0.15)
        leg = length * rng.uniform(0.25, 0.4)
        c = np.array([0, 0, leg + th * 0.5])
        torso = add(_Ellipsoid(c, np.eye(3), np.array([tl, tw, th])), -1, c, 0.0)
        limb_r = length * rng.uniform(0.025, 0.04)
        for sx in (-1, 1):
            for sy in (-1, 1):
                start = c + [sx * tl * 0.65, sy * tw * 0.55, -th * 0.4]
                limb(start, np.array([rng.normal(0, 0.15), 0, -1.0]), (leg * 0.55, leg * 0.55), limb_r, torso, 0.8)
        neck0 = c + [tl * 0.85, 0, th * 0.4]
        ndir = np.array([1.0, 0, rng.uniform(0.5, 1.5)])
        ndir /= np.linalg.norm(ndir)
        nl = length * rng.uniform(0.12, 0.25)
        n_id = add(_Capsule(neck0, neck0 + ndir * nl, th * 0.45, th * 0.35), torso, neck0, 0.6)
        hr = th * rng.uniform(0.5, 0.7)
        head_rot = np.eye(3)
        add(_Ellipsoid(neck0 + ndir * (nl + hr * 0.6) + [hr * 0.5, 0, 0], head_rot, np.array([hr * 1.5, hr * 0.8, hr * 0.8])),
            n_id, neck0 + ndir * nl, 0.6)
        tail0 = c + [-tl * 0.95, 0, th * 0.3]
        tdir = np.array([-1.0, 0, rng.uniform(-0.5, 1.0)])
        tdir /= np.linalg.norm(tdir)
        tlen = length * rng.uniform(0.1, 0.3)
        t1 = add(_Capsule(tail0, tail0 + tdir * tlen / 2, th * 0.15, th * 0.12), torso, tail0, 0.8)
        add(_Capsule(tail0 + tdir * tlen / 2, tail0 + tdir * tlen, th * 0.12, th * 0.06), t1, tail0 + tdir * tlen / 2, 0.8)

    p, nrm, ids = _sample_union(prims, rng)
    p = _add_bumps(p, nrm, rng, int(rng.integers(30, 70)))
    # skinning weights: soft-min over the distance to every primitive (smooth at the joints)
    dist = np.stack([np.abs(pr.sdf(p)) for pr in prims], axis=1)         # (C, B)
    dist[np.arange(len(p)), ids] = np.minimum(dist[np.arange(len(p)), ids], 0.0)
    w = np.exp(-(dist - dist.min(1, keepdims=True)) / 0.02)
    w /= w.sum(1, keepdims=True)
    states = []
    for _ in range(NUM_STATES):
        glob = [np.eye(4) for _ in prims]
        for b in range(len(prims)):                                       # parents come first by construction
            r = _axis_angle(rng.normal(size=3), rng.uniform(0, max_angle[b])) if max_angle[b] > 0 else np.eye(3)
            local = np.eye(4)
            local[:3, :3] = r
            local[:3, 3] = joint[b] - r @ joint[b]
            glob[b] = (glob[parent[b]] if parent[b] >= 0 else np.eye(4)) @ local
        posed = np.zeros_like(p)
        for b, g in enumerate(glob):
            posed += w[:, b:b + 1] * (p @ g[:3, :3].T + g[:3, 3])
        states.append(posed)
    return p, states


def _sheet(rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray]]:
    w, h = rng.uniform(0.6, 1.6, size=2)
    n = int(w * h / SPACING ** 2)
    p = np.stack([rng.uniform(-w / 2, w / 2, n), rng.uniform(-h / 2, h / 2, n), np.zeros(n)], axis=1)
    p[:, 2] += _rbf_field(p, rng, 6, 0.2, 0.04)[:, 2]                    # a gentle rest drape
    nrm = np.tile([0.0, 0.0, 1.0], (n, 1))
    p = _add_bumps(p, nrm, rng, int(rng.integers(25, 60)))
    states = []
    for _ in range(NUM_STATES):
        q = p.copy()
        for _ in range(int(rng.integers(1, 3))):                          # folds about random in-plane lines
            d = rng.normal(size=2)
            d = np.array([d[0], d[1], 0.0]) / np.linalg.norm(d)
            normal = np.cross(d, [0, 0, 1.0])
            o = np.array([rng.uniform(-w / 3, w / 3), rng.uniform(-h / 3, h / 3), 0.0])
            s = (q - o) @ normal
            ang = rng.uniform(-1.6, 1.6) / (1 + np.exp(-s / 0.05))        # smooth fold angle per point
            rel = q - o
            c, sn = np.cos(ang)[:, None], np.sin(ang)[:, None]
            # Rodrigues about the fold line d: v cos + (d x v) sin + d (d . v)(1 - cos)
            q = o + rel * c + np.cross(d, rel) * sn + d * (rel @ d)[:, None] * (1 - c)
        q += _rbf_field(q, rng, 5, 0.25, 0.06)
        states.append(q)
    return p, states


def _blob(rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray]]:
    radii = rng.uniform(0.2, 0.6, size=3)
    e = _Ellipsoid(np.zeros(3), random_rotation(rng), radii)
    p, nrm = e.sample(int(e.area() / SPACING ** 2), rng)
    p += nrm * _rbf_field(p, rng, 8, 0.15, 0.06)[:, :1]                   # lumps
    p = _add_bumps(p, nrm, rng, int(rng.integers(30, 60)))
    main = e.rot[:, int(np.argmax(radii))]
    states = []
    for _ in range(NUM_STATES):
        q = p + _rbf_field(p, rng, 6, 0.3, 0.07)
        s = q @ main                                                       # twist and bend along the main axis
        tw = (rng.uniform(-1.0, 1.0) * s / radii.max())[:, None]
        # Rodrigues about the main axis, per point (angle grows along the axis)
        q = q * np.cos(tw) + np.cross(main, q) * np.sin(tw) + main * (q @ main)[:, None] * (1 - np.cos(tw))
        q += np.outer(s ** 2, _frame(main)[0]) * rng.uniform(-0.4, 0.4)
        states.append(q)
    return p, states


_FAMILIES = (("articulated", _articulated, 0.5), ("sheet", _sheet, 0.2), ("blob", _blob, 0.3))


def make_sequence(seed: int) -> Sequence:
    """Shape ``seed`` in NUM_STATES deformation states (world frame, z up, centred near the origin)."""
    rng = np.random.default_rng([seed, 4])
    probs = np.array([f[2] for f in _FAMILIES])
    k = int(rng.choice(len(_FAMILIES), p=probs / probs.sum()))
    _, states = _FAMILIES[k][1](rng)
    st = np.stack(states)
    st -= st.reshape(-1, 3).mean(0)
    return Sequence(seed, _FAMILIES[k][0], st)


# ------------------------------------------------------------------------------------------ rendering


def _look_at(eye: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Camera-to-world (4, 4), OpenCV axes (z forward, y down), small random roll."""
    z = target - eye
    z /= np.linalg.norm(z)
    up = np.array([0, 0, 1.0]) if abs(z[2]) < 0.95 else np.array([1.0, 0, 0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z], axis=1) @ _axis_angle(np.array([0, 0, 1.0]), rng.uniform(-0.3, 0.3))
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, eye
    return t


def render_view(world: np.ndarray, T_cam_to_world: np.ndarray, rng: np.random.Generator,
                dropout: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Visible samples from a pinhole camera by z-buffer: world (C, 3) -> points (n, 3) cam frame, index (n,)."""
    inv = np.linalg.inv(T_cam_to_world)
    pc = world @ inv[:3, :3].T + inv[:3, 3]
    z = pc[:, 2]
    dist = float(np.median(z))
    f = dist / PIXEL
    uv = pc[:, :2] / np.maximum(z, 1e-3)[:, None] * f
    ij = np.floor(uv).astype(np.int64)
    ij -= ij.min(0)
    res = ij.max(0) + 1
    flat = ij[:, 1] * res[0] + ij[:, 0]
    zbuf = np.full(int(res.prod()), np.inf)
    np.minimum.at(zbuf, flat, z)
    zmin = minimum_filter(zbuf.reshape(res[1], res[0]), size=3).ravel()
    vis = (z > 0.1) & (z <= zmin[flat] + 0.025)
    vis &= rng.random(len(z)) > dropout
    idx = np.nonzero(vis)[0]
    p = pc[idx]
    ray = p / np.linalg.norm(p, axis=1, keepdims=True)
    p = p + ray * rng.normal(0, DEPTH_NOISE, size=(len(p), 1))
    return p, idx.astype(np.int64)


def make_deform_fragments(seed: int, num_fragments: int = 8) -> tuple[Sequence, list[DeformFragment]]:
    """Sequence ``seed`` and ``num_fragments`` partial views; fragment i shows state i % NUM_STATES."""
    seq = make_sequence(seed)
    rng = np.random.default_rng([seed, 5])
    frags = []
    for i in range(num_fragments):
        state = i % NUM_STATES
        world = seq.states[state]
        center = world.mean(0)
        extent = float(np.linalg.norm(world.max(0) - world.min(0)))
        az, el = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(-10), np.radians(55))
        eye = center + (1.3 * extent + rng.uniform(0.5, 1.5)) * np.array(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        t = _look_at(eye, center + rng.normal(0, 0.05, 3), rng)
        pts, idx = render_view(world, t, rng)
        frags.append(DeformFragment(pts, idx, state, t))
    return seq, frags


def warped_in(seq: Sequence, canon: np.ndarray, state: int, T_cam_to_world: np.ndarray) -> np.ndarray:
    """Positions of canonical samples in ``state``, expressed in a camera frame: (n,) -> (n, 3)."""
    inv = np.linalg.inv(T_cam_to_world)
    return seq.states[state][canon] @ inv[:3, :3].T + inv[:3, 3]


def fragment_pair(seq: Sequence, frags: list[DeformFragment], i: int, j: int) -> DeformPair:
    s, r = frags[i], frags[j]
    warped = warped_in(seq, s.canon, r.state, r.T_cam_to_world)
    ov = 0.0
    if len(r.points) and len(s.points):
        d, _ = cKDTree(r.points).query(warped, k=1, distance_upper_bound=OVERLAP_RADIUS)
        ov = float(np.isfinite(d).mean())
    return DeformPair(s.points, r.points, warped, ov, seq.kind, seq.seed, (s.state, r.state))


def pairs_in_range(seed: int, lo: float, hi: float, count: int, rng: np.random.Generator,
                   num_fragments: int = 8) -> list[DeformPair]:
    """Up to ``count`` pairs of sequence ``seed`` with overlap in [lo, hi), different states, random order."""
    seq, frags = make_deform_fragments(seed, num_fragments)
    out = []
    cands = [(i, j) for i in range(len(frags)) for j in range(len(frags)) if frags[i].state != frags[j].state]
    for c in rng.permutation(len(cands)):
        p = fragment_pair(seq, frags, *cands[int(c)])
        if lo <= p.overlap < hi:
            out.append(p)
            if len(out) >= count:
                break
    return out
