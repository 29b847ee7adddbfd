"""Photometric refinement of a camera pose against a coloured cloud (RGB only, route "matching").

The matching route's pose comes from patch <-> superpoint matches at the model's 160 x 120 input: a superpoint
centre stands for the patch centre, so the pose is only as fine as those (an 8-pixel patch, superpoints some
10 cm apart). When the cloud has colours, the image itself can finish the job: move the camera so that the
cloud's points, projected into the image, land on pixels of their own colour (direct image alignment, as in
photometric visual odometry, here with a 3-D map instead of a second image).

    cost(T) = sum over visible points i, channels c of  rho( I_c(pi(T X_i)) - (a_c * colour_ic + b_c) )

* rho: Huber; (a_c, b_c): a per-channel gain and offset fitted by least squares at every iteration (the cloud
  was captured under another exposure and white balance);
* visible: in front of the camera, inside the image, and not behind another cloud point at the same pixel
  (a z-buffer at the level's resolution);
* Gauss-Newton with Levenberg-Marquardt damping on a left perturbation of T, coarse to fine over an image
  pyramid (blurred, so that a pose a few pixels off still sees the slope towards the right one).

A step is kept only where it lowers the cost; the result says how far the pose moved and what the cost did,
and the caller decides whether to keep it. The route first lets the image choose among the PnP's hypotheses
(``choose_and_refine``), then searches around the chosen pose (``polish``): Gauss-Newton only finds the minimum
of its own basin, and many answers a few degrees off sit in a shallow one next to the right pose's (on
development views the true pose explained more of the image than the answer for most such near misses).
Pure NumPy (+ OpenCV for the pyramid and Rodrigues).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.pipeline.hypotheses import agrees, pose_distance
from service.pipeline.pose import rotvec_to_matrix

F64 = NDArray[np.float64]

# levels: the pyramid's widths in pixels, coarse to fine (never above the image's own); 160 is the i2c model's
# input, where the pose was found. Coarser starts (80 px) and more iterations were tried on 20 development views:
# no more poses converged, and wrong ones wandered further (see docs/findings.md). 15,000 points: the same 10 of
# 20 development views converge as with 30,000 or 10,000, in half the time of 30,000
PHOTOMETRIC_DEFAULTS = {"photometric_widths": [160, 320], "photometric_iterations": 12, "photometric_points": 15000,
                        "photometric_huber": 0.1}
# the choice among the PnP's hypotheses (choose_and_refine): score them all by photometric_scores (score_points
# cloud points, image at score_width), refine the ``candidates`` best distinct ones quickly (quick_points,
# quick_widths), take the one that explains most, refine it fully. 0 candidates: refine the PnP's own pick only.
# On 60 development views (bench/i2c_choice_probe.py) this took route matching from 23 to 36 right poses; 1
# candidate 26, 8 candidates 35 (docs/findings.md)
DISTINCT_M, DISTINCT_DEG = 0.2, 10.0     # poses closer than this in translation and rotation count as one
# plan_weight: the choice's criterion is explained + plan_weight * (the hypothesis' plan support / the best support),
# so that where the colours explain little either way the matcher's plan can decide; with_pick: the PnP's own pick
# (the best supported pose) is refined too when no candidate agrees with it. On 120 development views (diffreg-i2c
# 0.2.5, bench/i2c_choice_probe.py): 85 right without either, 87 with weights 0.15 or 0.3 (2 gained, 0 lost), 86 at
# 0.6, 84 at 1.0; with the pick and 0.6, 88 (4 gained, 1 lost), served (bench/results/i2c_choice_probe-120-plan*-0.2.5.json).
# plan_candidates: that many more of the best supported hypotheses as candidates; 2 or 4: 89, one view over the
# 0.1 m line (0.167 -> 0.098 m), for one or three more refinements a view: off
CHOICE_DEFAULTS = {"photometric_candidates": 4, "photometric_score_points": 2000, "photometric_score_width": 80,
                   "photometric_quick_points": 5000, "photometric_quick_widths": [160],
                   "photometric_plan_weight": 0.6, "photometric_with_pick": True, "photometric_plan_candidates": 0}
# the search around the answer (polish): a pose a few degrees off often sits in a local minimum of the photometric
# cost that a start nearby escapes. Each round scores ``photometric_search_poses`` poses near the answer so far (the
# camera turned about its centre by up to ``photometric_search_deg``, its centre moved by N(0, photometric_search_m^2)
# per axis), quick-refines the ``photometric_search_candidates`` best distinct ones and keeps the best where it
# explains more; the winner is refined fully. On 120 development views (bench/i2c_choice_probe.py, diffreg-i2c
# 0.2.5) 80 -> 85 right (5 gained, 0 lost), the route's median time 1.44 -> 1.83 s in the same run
# (bench/results/i2c_choice_probe-120-fast-0.2.5.json; the first form, which refined fully before and after the
# search: 83 right, +0.73 s, bench/results/i2c_choice_probe-120-search-0.2.5.json; docs/findings.md)
SEARCH_DEFAULTS = {"photometric_search_rounds": 2, "photometric_search_poses": 400, "photometric_search_deg": 8.0,
                   "photometric_search_m": 0.1, "photometric_search_candidates": 2}


@dataclass
class PhotometricResult:
    transformation: F64          # (4, 4) refined T_cloud_to_camera (the input where nothing improved)
    cost_before: float           # mean robust cost per visible point and channel, at the finest level
    cost_after: float
    visible: int                 # visible points at the finest level, final pose
    visible_before: int          # the same for the input pose
    explained: float             # 1 - residual / total sum of squares of the image colours at the visible points,
                                 # finest level, final pose (after the gain / offset fit); -inf when nothing is seen
    moved_m: float               # how far the camera centre moved
    turned_deg: float            # how far it turned
    measured_at: tuple[int, int] = (0, 0)   # (image width, cloud points) of the finest level, where the costs and
                                            # explained were measured: results compare only where these agree
    search_improved: bool = False           # polish: a pose found by the search around the start replaced it


def _bilinear(img: NDArray[np.float32], u: F64, v: F64) -> NDArray[np.float32]:
    """img (h, w, c) at float pixel positions (inside [0, w-1] x [0, h-1]) -> (n, c) float32 (row gathers from
    the flattened image: 2.5x faster than 2-D fancy indexing in float64, same values to 1e-7)."""
    h, w, ch = img.shape
    u0 = np.clip(np.floor(u).astype(np.int64), 0, w - 2)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, h - 2)
    flat = img.reshape(-1, ch)
    i = v0 * w + u0
    du, dv = (u - u0).astype(np.float32)[:, None], (v - v0).astype(np.float32)[:, None]
    a, b = np.take(flat, i, axis=0), np.take(flat, i + 1, axis=0)
    c, d = np.take(flat, i + w, axis=0), np.take(flat, i + w + 1, axis=0)
    top = a + (b - a) * du
    return top + (c + (d - c) * du - top) * dv


def _visible(pc: F64, k: F64, w: int, h: int) -> tuple[NDArray[np.bool_], F64, F64]:
    """Camera-frame points -> (visible mask, u, v): in front, inside the image (one pixel margin), and the
    nearest at their pixel (within 3 % + 2 cm of it)."""
    z = pc[:, 2]
    front = z > 1e-3
    zz = np.where(front, z, 1.0)
    u = k[0, 0] * pc[:, 0] / zz + k[0, 2]
    v = k[1, 1] * pc[:, 1] / zz + k[1, 2]
    inside = front & (u >= 0.5) & (u <= w - 1.5) & (v >= 0.5) & (v <= h - 1.5)
    idx = np.flatnonzero(inside)
    if len(idx) == 0:
        return inside, u, v
    pix = np.round(v[idx]).astype(np.int64) * w + np.round(u[idx]).astype(np.int64)
    zbuf = np.full(w * h, np.inf)
    np.minimum.at(zbuf, pix, z[idx])
    vis = np.zeros(len(z), bool)
    vis[idx] = z[idx] <= zbuf[pix] * 1.03 + 0.02
    return vis, u, v


def _affine(obs: F64, col: F64) -> tuple[F64, F64]:
    """Per channel, a and b minimising |obs - (a col + b)|^2 -> (3,), (3,); a kept in [0.25, 4]. The sums come
    from one product [1, col, obs]^T [1, col, obs] (faster than column means and centred products;
    float64, the same a and b to 1e-10 for colours in [0, 1])."""
    n = len(col)
    a7 = np.empty((n, 7))
    a7[:, 0] = 1.0
    a7[:, 1:4], a7[:, 4:7] = col, obs
    s = a7.T @ a7
    cm, om = s[0, 1:4] / n, s[0, 4:7] / n
    var = np.diagonal(s[1:4, 1:4]) / n - cm * cm
    cov = np.diagonal(s[1:4, 4:7]) / n - cm * om
    a = np.where(var > 1e-6, cov / np.maximum(var, 1e-6), 1.0)
    a = np.clip(a, 0.25, 4.0)
    return a, om - a * cm


def _huber(r: F64, delta: float) -> tuple[F64, F64]:
    """Robust cost and IRLS weight of residuals r."""
    ar = np.abs(r)
    cost = np.where(ar <= delta, 0.5 * r * r, delta * (ar - 0.5 * delta))
    return cost, np.where(ar <= delta, 1.0, delta / np.maximum(ar, 1e-12))


def _level_width(image01: NDArray[np.floating], width: int) -> int:
    """The width of ``_level``'s image for a level of ``width`` pixels."""
    return max(8, int(width)) if int(width) < image01.shape[1] else int(image01.shape[1])


def _level(image01: NDArray[np.float32], width: int, cv2: Any) -> NDArray[np.float32]:
    """The image at ``width`` pixels (area average; never enlarged), aspect kept, blurred by one pixel."""
    h, w = image01.shape[:2]
    lw = _level_width(image01, width)
    if lw < w:
        image01 = cv2.resize(image01, (lw, max(8, int(round(h * width / w)))), interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur(image01, (0, 0), 1.0)


def _fit(t: F64, pts: F64, col: F64, img: NDArray[np.float32], k: F64, fixed: bool = False
         ) -> tuple[F64 | None, F64 | None, int]:
    """Project, sample the image and fit the gain / offset -> (observed colours, residuals, points used); the
    arrays are None under 50 points. ``fixed``: every given point inside the image is used; else the
    z-buffered visible ones."""
    pc = pts @ t[:3, :3].T + t[:3, 3]
    h, w = img.shape[:2]
    if fixed:
        z = pc[:, 2]
        zz = np.where(z > 1e-3, z, 1.0)
        u, v = k[0, 0] * pc[:, 0] / zz + k[0, 2], k[1, 1] * pc[:, 1] / zz + k[1, 2]
        vis = (z > 1e-3) & (u >= 0.5) & (u <= w - 1.5) & (v >= 0.5) & (v <= h - 1.5)
    else:
        vis, u, v = _visible(pc, k, w, h)
    n = int(vis.sum())
    if n < 50:
        return None, None, n
    if n < len(vis):                            # (in a step's cost, usually every point is still inside)
        u, v, col = u[vis], v[vis], col[vis]
    obs = _bilinear(img, u, v)
    a, b = _affine(obs, col)
    return obs, obs - (a * col + b), n


def _cost(t: F64, pts: F64, col: F64, img: NDArray[np.float32], k: F64, huber: float,
          fixed: bool = False) -> tuple[float, int]:
    """Mean robust cost per point and channel -> (cost, points used; inf under 50 points). ``fixed``: over all
    the given points (those that leave the image cost an outlier's 1.5 huber^2 each), so that a step cannot
    lower the cost by looking away; else over the points visible under t (z-buffered)."""
    _, res, n = _fit(t, pts, col, img, k, fixed)
    if res is None:
        return np.inf, n
    c = _huber(res, huber)[0].sum()
    total = c + (len(pts) - n) * 3 * 1.5 * huber * huber if fixed else c
    return float(total / (3 * (len(pts) if fixed else n))), n


def _final(t: F64, pts: F64, col: F64, img: NDArray[np.float32], k: F64, huber: float
           ) -> tuple[float, int, float]:
    """At the finest level, from one fit: the visible points' mean robust cost, their count, and how much of
    the image's colour variation there the cloud's colours explain (R^2; -inf under 50 points)."""
    obs, res, n = _fit(t, pts, col, img, k)
    if obs is None or res is None:
        return np.inf, n, -np.inf
    sst = float(((obs - obs.mean(0)) ** 2).sum())
    return float(_huber(res, huber)[0].sum() / (3 * n)), n, 1.0 - float((res ** 2).sum()) / max(sst, 1e-12)


def refine_photometric(t_cloud_to_camera: F64, image01: NDArray[np.float32], k: F64, points: F64, colors: F64,
                       cv2: Any, photometric_widths: list[int] = (160, 320), photometric_iterations: int = 12,
                       photometric_points: int = 15000, photometric_huber: float = 0.1, seed: int = 0
                       ) -> PhotometricResult:
    """Refine T_cloud_to_camera so that the cloud's colours agree with the image (see the module doc).

    image01 (H, W, 3) float RGB in [0, 1] at the intrinsics k (3, 3); points (n, 3) and colors (n, 3) in [0, 1]
    (subsampled to ``photometric_points``)."""
    t0 = np.asarray(t_cloud_to_camera, np.float64)
    pts, col = np.asarray(points, np.float64), np.asarray(colors, np.float64)
    if len(pts) > photometric_points:
        keep = np.random.default_rng(seed).choice(len(pts), int(photometric_points), replace=False)
        pts, col = pts[keep], col[keep]
    img_full = np.ascontiguousarray(image01, np.float32)
    t = t0.copy()
    levels = [int(f) for f in photometric_widths] or [img_full.shape[1]]
    before = after = np.inf
    n_vis = n_before = 0
    explained = -np.inf
    step = np.zeros(6)
    for li, f in enumerate(levels):
        img = _level(img_full, f, cv2)
        sx, sy = img.shape[1] / img_full.shape[1], img.shape[0] / img_full.shape[0]
        kl = np.array([[k[0, 0] * sx, 0, (k[0, 2] + 0.5) * sx - 0.5], [0, k[1, 1] * sy, (k[1, 2] + 0.5) * sy - 0.5],
                       [0, 0, 1.0]])
        if int(photometric_iterations) > 0:          # (0: only measure the given pose, as polish does)
            gy, gx = np.gradient(img, axis=(0, 1))
            stack = np.ascontiguousarray(np.concatenate([img, gx, gy], axis=2))    # one gather for colour + slopes
        if li == len(levels) - 1:
            before, n_before = _cost(t0, pts, col, img, kl, photometric_huber)
        lam = 1e-3
        for _ in range(int(photometric_iterations)):
            pc = pts @ t[:3, :3].T + t[:3, 3]
            vis, u, v = _visible(pc, kl, img.shape[1], img.shape[0])
            if vis.sum() < 50:
                break
            X, uu, vv, c = pc[vis], u[vis], v[vis], col[vis]
            sampled = _bilinear(stack, uu, vv)
            obs, gu, gv = sampled[:, :3], sampled[:, 3:6], sampled[:, 6:]      # (m, 3) each, per channel
            a, b = _affine(obs, c)
            r = obs - (a * c + b)                                             # (m, 3)
            hub, wgt = _huber(r, photometric_huber)
            cost = float(hub.mean())          # = _cost(t, pts[vis], ..., fixed=True): all of them are inside
            x, y, z = X[:, 0:1], X[:, 1:2], X[:, 2:3]
            iz = 1.0 / z
            # d r / d (v, w) for X' = X + w x X + v: a_vec = grad I . d pi / d X (per channel), J = [a_vec, X x a_vec]
            J = np.empty((len(X), 3, 6))                                       # (m, 3 ch, 6), written in place
            ax, ay = J[..., 0], J[..., 1]
            np.multiply(gu, kl[0, 0] * iz, out=ax)
            np.multiply(gv, kl[1, 1] * iz, out=ay)
            az = J[..., 2]
            np.multiply(-(ax * x + ay * y), iz, out=az)
            J[..., 3], J[..., 4], J[..., 5] = y * az - z * ay, z * ax - x * az, x * ay - y * ax
            J = J.reshape(-1, 6)
            pv = pts[vis]
            rr, ww = r.reshape(-1), wgt.reshape(-1)
            H = (J * ww[:, None]).T @ J
            g = (J * ww[:, None]).T @ rr
            improved = False
            for _ in range(6):
                try:
                    step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
                except np.linalg.LinAlgError:
                    break
                rd, _ = cv2.Rodrigues(step[3:].reshape(3, 1))
                tn = np.eye(4)
                tn[:3, :3] = rd @ t[:3, :3]
                tn[:3, 3] = rd @ t[:3, 3] + step[:3]
                cn, _ = _cost(tn, pv, c, img, kl, photometric_huber, fixed=True)
                if cn < cost:
                    t, cost, lam, improved = tn, cn, max(lam / 3.0, 1e-6), True
                    break
                lam *= 10.0
            if not improved or np.abs(step).max() < 1e-5:
                break
        if li == len(levels) - 1:
            after, n_vis, explained = _final(t, pts, col, img, kl, photometric_huber)
    return PhotometricResult(t, float(before), float(after), int(n_vis), int(n_before), float(explained),
                             *camera_motion(t0, t), measured_at=(int(img.shape[1]), len(pts)))


def camera_motion(a: F64, b: F64) -> tuple[float, float]:
    """How far pose b's camera is from pose a's (T_cloud_to_camera each): (distance between the camera centres,
    rotation angle in degrees)."""
    moved = float(np.linalg.norm(b[:3, :3].T @ b[:3, 3] - a[:3, :3].T @ a[:3, 3]))
    return moved, pose_distance(a, b)[0]


def _bilinear_planes(img: NDArray[np.float32]) -> list[tuple[NDArray[np.float32], ...]]:
    """Per channel of img (h, w, c), four flat (h * w,) tables for bilinear sampling at the flat index
    i = v0 w + u0: the value at i, the step to i + 1, the value at i + w and the step from there to i + w + 1
    (the rows past the image's end repeat its last pixel; a sample never reads them). A sample then gathers
    at i alone, with the same float32 differences as the four-corner form (``_bilinear``)."""
    h, w, ch = img.shape
    flat = np.ascontiguousarray(img, np.float32).reshape(-1, ch)
    below = np.concatenate([flat[w:], np.repeat(flat[-1:], w, 0)])
    right = np.concatenate([flat[1:], flat[-1:]]) - flat
    below_right = np.concatenate([below[1:], below[-1:]]) - below
    return [tuple(np.ascontiguousarray(a[:, c]) for a in (flat, right, below, below_right)) for c in range(ch)]


def photometric_scores(poses: F64, image01: NDArray[np.float32], k: F64, points: F64, colors: F64, cv2: Any,
                       width: int = 80, chunk: int = 32) -> F64:
    """How well each of H candidate poses (H, 4, 4) explains the image by the cloud's colours -> (H,): the R^2 of
    a per-channel gain / offset fit of the image colours (at ``width`` pixels, blurred) at the points' projections
    to their colours, over the points that land inside the image (-inf under 50 of them; a gain below 0 counts
    as 0). No z-buffer: a coarse test for many poses at once, to choose which to refine. points (n, 3) (a few
    thousand), colors (n, 3). float32, sums only (one GEMM projects a chunk of poses). ``chunk``: poses at a
    time; 32 keeps a chunk's (chunk, n) arrays in cache (with the planes, 0.6x the time of 128 poses and four
    gathers by index; the same scores to 1e-12, the same ranking on development views)."""
    img = _level(np.ascontiguousarray(image01, np.float32), width, cv2)
    h, w = img.shape[:2]
    sx, sy = w / image01.shape[1], h / image01.shape[0]
    fx, fy, cx, cy = (np.float32(x) for x in (k[0, 0] * sx, k[1, 1] * sy, (k[0, 2] + 0.5) * sx - 0.5,
                                               (k[1, 2] + 0.5) * sy - 0.5))
    planes = _bilinear_planes(img)
    col = np.asarray(colors, np.float32)
    col64 = col.astype(np.float64)
    pts_t = np.asarray(points, np.float32).T
    poses = np.asarray(poses, np.float64)
    out = np.full(len(poses), -np.inf)
    for c0 in range(0, len(poses), chunk):
        t = poses[c0:c0 + chunk]
        hh = len(t)
        q = (t[:, :3, :3].reshape(3 * hh, 3).astype(np.float32) @ pts_t).reshape(hh, 3, -1)
        q += t[:, :3, 3].astype(np.float32)[:, :, None]
        z = q[:, 2]
        front = z > 1e-3
        zz = np.where(front, z, np.float32(1.0))
        u = fx * q[:, 0] / zz + cx
        v = fy * q[:, 1] / zz + cy
        wgt = (front & (u >= 0.5) & (u <= w - 1.5) & (v >= 0.5) & (v <= h - 1.5)).astype(np.float32)
        u = np.clip(u, 0.0, w - 1.000001)
        v = np.clip(v, 0.0, h - 1.000001)
        u0, v0 = np.minimum(u.astype(np.int32), w - 2), np.minimum(v.astype(np.int32), h - 2)
        du, dv = u - u0.astype(np.float32), v - v0.astype(np.float32)           # float32 throughout
        i = v0 * w + u0
        n = wgt.sum(1, dtype=np.float64)
        so, soo, soc = (np.zeros((hh, 3)) for _ in range(3))
        for ch, (f, right, below, below_right) in enumerate(planes):      # planar: one channel at a time
            top = np.take(f, i)
            top += np.take(right, i) * du
            bot = np.take(below, i)
            bot += np.take(below_right, i) * du
            obs = top + (bot - top) * dv                                  # (hh, n)
            ow = obs * wgt
            so[:, ch], soo[:, ch] = ow.sum(1, dtype=np.float64), (ow * obs).sum(1, dtype=np.float64)
            soc[:, ch] = ow.astype(np.float64) @ col64[:, ch]
        sc, scc = wgt.astype(np.float64) @ col, wgt.astype(np.float64) @ (col64 ** 2)
        nn = np.maximum(n, 1.0)[:, None]
        sxx, syy, sxy = scc - sc * sc / nn, soo - so * so / nn, soc - so * sc / nn    # centred, per channel
        a = np.clip(sxy / np.maximum(sxx, 1e-6 * nn), 0.0, 4.0)
        ssr = (syy - 2 * a * sxy + a * a * sxx).sum(1)
        r2 = 1.0 - ssr / np.maximum(syy.sum(1), 1e-12)
        out[c0:c0 + hh] = np.where(n >= 50, r2, -np.inf)
    return out


def distinct_poses(poses: F64, n: int, metres: float = DISTINCT_M, degrees: float = DISTINCT_DEG) -> list[int]:
    """Indices of the first n poses (H, 4, 4), in the given order, that differ from every earlier chosen one by
    more than ``metres`` in translation or ``degrees`` in rotation (do not ``agree`` with it)."""
    out: list[int] = []
    add_distinct(out, poses, range(len(poses)), n, metres, degrees)
    return out


def add_distinct(chosen: list[int], poses: F64, order: Any, n: int, metres: float = DISTINCT_M,
                 degrees: float = DISTINCT_DEG) -> None:
    """Append to ``chosen`` (indices into poses) up to n more from ``order``, each one that agrees with no pose
    chosen so far (see ``distinct_poses``)."""
    added = 0
    for i in order:
        if added >= n:
            break
        if not any(agrees(poses[i], poses[j], degrees, metres) for j in chosen):
            chosen.append(int(i))
            added += 1


def best_distinct(poses: F64, image01: NDArray[np.float32], k: F64, points: F64, colors: F64, cv2: Any,
                  rng: np.random.Generator, n: int, score_points: int, score_width: int) -> list[int]:
    """Indices into poses (H, 4, 4) of the ``n`` best distinct ones by ``photometric_scores`` (on ``score_points``
    cloud points drawn with rng, image at ``score_width``), best first."""
    pick = rng.choice(len(points), min(len(points), int(score_points)), replace=False)
    scores = photometric_scores(poses, image01, k, points[pick], colors[pick], cv2, int(score_width))
    order = np.argsort(-scores, kind="stable")
    return [int(order[i]) for i in distinct_poses(poses[order], int(n))]


def quick_settings(refine: dict[str, Any], points: int, widths: list[int]) -> dict[str, Any]:
    """refine_photometric's settings for a quick refinement: ``refine`` with fewer points and the quick levels."""
    return {**refine, "photometric_points": int(points), "photometric_widths": list(widths)}


def finer_than(refine: dict[str, Any], quick_widths: list[int]) -> dict[str, Any]:
    """refine_photometric's settings ``refine`` with only the levels finer than the quick ones (the finest quick
    level where none is)."""
    finer = [w for w in refine.get("photometric_widths", PHOTOMETRIC_DEFAULTS["photometric_widths"])
             if int(w) > max(int(x) for x in quick_widths)]
    return {**refine, "photometric_widths": finer or list(quick_widths)[-1:]}


@dataclass
class Choice:
    """What choose_and_refine did."""

    refinement: PhotometricResult    # the full refinement of the chosen start, measured against the hypothesis
    hypothesis: F64                  # (4, 4) the chosen hypothesis, as the PnP gave it
    start: F64                       # (4, 4) where the full refinement started (the hypothesis, quick-refined)
    scored: int                      # hypotheses scored
    refined: int                     # candidates refined quickly
    chosen_rank: int                 # the chosen candidate's rank by score (0: the best scored; -1: no choice)


def choose_and_refine(poses: F64, image01: NDArray[np.float32], k: F64, points: F64, colors: F64, cv2: Any,
                      seed: int = 0, photometric_candidates: int = 4, photometric_score_points: int = 2000,
                      photometric_score_width: int = 80, photometric_quick_points: int = 5000,
                      photometric_quick_widths: list[int] = (160,), refine_fully: bool = True,
                      support: F64 | None = None, photometric_plan_weight: float = 0.6,
                      photometric_with_pick: bool = True, photometric_plan_candidates: int = 0,
                      **refine: Any) -> Choice:
    """Pick among H pose hypotheses (H, 4, 4), the PnP's own pick first, by the image, then refine the pick.

    1. every hypothesis is scored by ``photometric_scores`` (R^2 of the colours, coarse image, no z-buffer);
    2. the ``photometric_candidates`` best distinct ones (0.2 m / 10 degrees apart), and the pick where none of
       them agrees with it, get a quick refinement;
    3. the one whose kept quick refinement explains most, plus its plan bonus (the first, when none was kept), is
       refined fully from where its quick refinement ended (at the levels finer than the quick one's only), and
       measured against the hypothesis it came from. ``photometric_candidates``
       0: step 3 on poses[0] only (the PnP's pick). ``refine_fully`` False: no step 3 where a quick refinement was kept;
       the Choice's refinement is then that quick one (``polish`` goes on from it: a full refinement here would
       be done twice).
    ``support`` (H,): each hypothesis' plan support (plan_pnp's scores), read with ``photometric_plan_weight`` and
    ``photometric_with_pick`` (see CHOICE_DEFAULTS); ``photometric_plan_candidates``: that many more candidates, the
    best supported hypotheses that agree with no candidate so far. ``refine``: refine_photometric's settings for the full
    refinement."""
    poses = np.asarray(poses, np.float64)
    if int(photometric_candidates) <= 0 or len(poses) == 1:
        return Choice(refine_photometric(poses[0], image01, k, points, colors, cv2, seed=seed, **refine),
                      poses[0], poses[0], 0, 0, -1)
    cand = best_distinct(poses, image01, k, points, colors, cv2, np.random.default_rng([seed, 11]),
                         photometric_candidates, photometric_score_points, photometric_score_width)
    if photometric_with_pick:
        add_distinct(cand, poses, [0], 1)
    if support is not None and int(photometric_plan_candidates) > 0:
        add_distinct(cand, poses, np.argsort(-np.asarray(support, np.float64), kind="stable"),
                     int(photometric_plan_candidates))
    prior = np.zeros(len(poses))
    if support is not None and float(photometric_plan_weight) != 0.0:
        sup = np.asarray(support, np.float64)
        prior = float(photometric_plan_weight) * sup / max(float(sup.max()), 1e-12)
    quick_kw = quick_settings(refine, photometric_quick_points, photometric_quick_widths)
    best: tuple[float, int, F64] = (-np.inf, 0, poses[cand[0]])     # (explained + plan bonus, rank, quick pose)
    quick: PhotometricResult | None = None
    for rank, i in enumerate(cand):
        q = refine_photometric(poses[i], image01, k, points, colors, cv2, seed=seed, **quick_kw)
        if keep_refined(q) and q.explained + prior[i] > best[0]:
            best, quick = (q.explained + prior[i], rank, q.transformation), q
    _, rank, start = best
    hyp = poses[cand[rank]]
    if quick is None:                               # nothing kept: a full refinement of the first candidate
        return Choice(refine_photometric(start, image01, k, points, colors, cv2, seed=seed, **refine), hyp, start,
                      len(poses), len(cand), rank)
    if not refine_fully:
        return Choice(quick, hyp, start, len(poses), len(cand), rank)
    refine = finer_than(refine, photometric_quick_widths)   # quick-refined: the full refinement skips its levels
    full = refine_photometric(start, image01, k, points, colors, cv2, seed=seed, **refine)
    # measured against the chosen hypothesis, as polish does: keep_refined then asks "better than the hypothesis?"
    # (against the quick start, a refinement of an already converged pose can end a hair above its cost)
    at_hyp = measure(hyp, image01, k, points, colors, cv2, seed, refine)
    return Choice(measured_against(full, hyp, at_hyp), hyp, start, len(poses), len(cand), rank)


def measure(t: F64, image01: NDArray[np.float32], k: F64, points: F64, colors: F64, cv2: Any, seed: int,
            refine: dict[str, Any]) -> PhotometricResult:
    """Pose t itself (no iteration) at the finest of ``refine``'s levels: its cost, visible points, explained."""
    return refine_photometric(t, image01, k, points, colors, cv2, seed=seed,
                              **{**refine, "photometric_iterations": 0})


def measured_against(r: PhotometricResult, reference: F64, at_reference: PhotometricResult) -> PhotometricResult:
    """r with the cost and visible points before taken from ``at_reference`` (reference measured where r was) and
    its motion from ``reference``: ``keep_refined`` then asks whether r is better than the reference."""
    moved, turned = camera_motion(reference, r.transformation)
    return replace(r, cost_before=at_reference.cost_before, visible_before=at_reference.visible_before,
                   moved_m=moved, turned_deg=turned)


def keep_refined(r: PhotometricResult, min_visible_share: float = 0.5) -> bool:
    """Whether to take the refined pose: a lower cost at the finest level, while still seeing at least
    ``min_visible_share`` of the points the input pose saw (a pose can lower a mean cost by looking away)."""
    return bool(np.isfinite(r.cost_after) and r.cost_after < r.cost_before
                and r.visible >= min_visible_share * r.visible_before)


def around(t: F64, n: int, degrees: float, metres: float, rng: np.random.Generator) -> F64:
    """t (4, 4) T_cloud_to_camera first, then n poses near it -> (n + 1, 4, 4): each camera turned about its own
    centre (a uniformly random axis, an angle uniform in [0, degrees]) and its centre moved by N(0, metres^2) per
    axis."""
    t = np.asarray(t, np.float64)
    centre = -t[:3, :3].T @ t[:3, 3]
    axes = rng.normal(size=(int(n), 3))
    axes /= np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-12)
    angles = np.radians(rng.uniform(0.0, float(degrees), int(n)))
    out = np.tile(np.eye(4), (int(n) + 1, 1, 1))
    out[0] = t
    for i in range(int(n)):
        c = centre + rng.normal(0.0, float(metres), 3)
        r = rotvec_to_matrix(axes[i] * angles[i]) @ t[:3, :3]
        out[i + 1, :3, :3], out[i + 1, :3, 3] = r, -r @ c
    return out


def search_around(t: F64, image01: NDArray[np.float32], k: F64, points: F64, colors: F64, cv2: Any, seed: Any = 0,
                  photometric_search_poses: int = 400, photometric_search_deg: float = 8.0,
                  photometric_search_m: float = 0.1, photometric_search_candidates: int = 2,
                  photometric_score_points: int = 2000, photometric_score_width: int = 80, **quick: Any
                  ) -> PhotometricResult | None:
    """One round of the search (see SEARCH_DEFAULTS): score the poses ``around`` t (t itself excluded), refine the
    best distinct ones with ``quick`` (refine_photometric's settings) -> the refinement that explains most (None when
    no pose was refined)."""
    rng = np.random.default_rng(seed)
    poses = around(t, int(photometric_search_poses), photometric_search_deg, photometric_search_m, rng)[1:]
    best: PhotometricResult | None = None
    for i in best_distinct(poses, image01, k, points, colors, cv2, rng, photometric_search_candidates,
                           photometric_score_points, photometric_score_width):
        q = refine_photometric(poses[i], image01, k, points, colors, cv2, **quick)
        if best is None or q.explained > best.explained:
            best = q
    return best


def polish(r: PhotometricResult, start: F64, image01: NDArray[np.float32], k: F64, points: F64, colors: F64,
           cv2: Any, seed: int = 0, photometric_search_rounds: int = 2, search: dict[str, Any] | None = None,
           photometric_quick_points: int = 5000, photometric_quick_widths: list[int] = (160,),
           reference: F64 | None = None, **refine: Any) -> PhotometricResult:
    """The search after the choice. r: a refinement ending at ``start`` (the quick one that
    ``choose_and_refine(refine_fully=False)`` hands over, or a full one).

    1. ``photometric_search_rounds`` rounds of ``search_around`` at the quick level (points, widths), each kept
       where it explains more than the pose so far (r's, quick-refined unless r is quick already, to begin with);
    2. a full refinement (``refine``) of the best, at the levels finer than the quick ones;
    3. the answer: that, or where it explains less, r when r is a full refinement, else start as it is.
    Measured at the finest level against ``reference`` (default start; the route gives the chosen hypothesis):
    cost_before and visible_before are reference's, moved and turned from it, so ``keep_refined`` asks "better
    than the reference?". ``search_improved``: a round found a better pose and the answer comes from it.
    ``search``: search_around's settings."""
    quick = quick_settings(refine, photometric_quick_points, photometric_quick_widths)
    kept = keep_refined(r)
    at_quick = (_level_width(image01, max(photometric_quick_widths)), min(len(points), int(photometric_quick_points)))
    if kept and r.measured_at == at_quick:
        cur = r                                         # already quick-refined (choose_and_refine's winner)
    else:
        cur = refine_photometric(r.transformation if kept else start, image01, k, points, colors, cv2, seed=seed,
                                 **quick)
    improved = False
    for i in range(int(photometric_search_rounds)):
        s = search_around(cur.transformation, image01, k, points, colors, cv2, seed=[seed, 23, i], **(search or {}),
                          **quick)
        if s is not None and s.explained > cur.explained:
            cur, improved = s, True
    fine = finer_than(refine, photometric_quick_widths)
    full = refine_photometric(cur.transformation, image01, k, points, colors, cv2, seed=seed, **fine)
    alt = r if kept and r.measured_at == full.measured_at else measure(start, image01, k, points, colors, cv2, seed,
                                                                         fine)
    answer = full if full.explained > alt.explained else alt
    ref = start if reference is None else np.asarray(reference, np.float64)
    # r's and measure(start)'s cost before are start's
    at_ref = alt if ref is start else measure(ref, image01, k, points, colors, cv2, seed, fine)
    return replace(measured_against(answer, ref, at_ref), search_improved=improved and answer is full)
