"""NonRigidPipeline: correspondences and a dense flow for a deforming pair (``mode=nonrigid``).

    points -> re-centre (float64) -> preprocess -> backbone.onnx -> DDIM loop (denoiser.onnx + NumPy, Gaussian
           x_T) -> mutual-max correspondences above flow.match_threshold (anchors) -> flow of EVERY source point
           by inverse-distance interpolation of the k nearest anchor flows (paper Sec. 3.3; official NFMR rule:
           anchors farther than flow.max_anchor_distance get no weight) -> best-fit rigid part (RANSAC)

Source points with no anchor within ``max_anchor_distance`` (regions the target does not see) take the flow of
the best-fit rigid part, so the flow is defined everywhere; ``flow_support`` says which points had anchors.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from service.pipeline import (ONE_SHOT_TEMPERATURE, Progress, _fine_index, _Timer, _uploaded_index, backbone_feed,
                              one_shot_plan, prepare_checked)
from service.pipeline.ddim import DdimSchedule
from service.pipeline.manifest import ModelManifest
from service.pipeline.pose import (apply_transform, batched_kabsch, extract_correspondences, make_transform,
                                   ransac_rigid)
from service.pipeline.preprocess import CloudInputs
from service.pipeline.sampler import sample

F64 = NDArray[np.float64]
FLOW_DEFAULTS = {"match_threshold": 0.1, "knn": 3, "max_anchor_distance": 0.1, "consistency": True,
                 "refine": False, "refine_neighbours": 32, "refine_sigma": 0.12, "refine_cut": 0.08, "refine_rounds": 4}
RIGID_ITERATIONS = 20000


def interpolate_flow(points: F64, anchors: F64, anchor_flow: F64, k: int, max_distance: float,
                     fallback: F64, rotations: F64 | None = None) -> tuple[F64, NDArray[np.bool_]]:
    """Inverse-distance blend of the k nearest anchor flows; anchors beyond ``max_distance`` get no weight.

    points (n, 3), anchors (a, 3), anchor_flow (a, 3), fallback (n, 3) used where no anchor is close enough
    -> flow (n, 3), supported (n,) bool. With ``rotations`` (a, 3, 3), each anchor's local rigid motion, an anchor
    predicts the flow at x as anchor_flow + (R - I)(x - anchor) instead of its own flow alone (a blend of local
    motions, as in embedded deformation), which follows bends between anchors."""
    n = len(points)
    if len(anchors) == 0:
        return fallback.copy(), np.zeros(n, dtype=bool)
    k = min(k, len(anchors))
    d, idx = cKDTree(anchors).query(points, k=k)
    d, idx = d.reshape(n, k), idx.reshape(n, k)
    w = np.where(d <= max_distance, 1.0 / (d + 1e-6), 0.0)                 # (n, k)
    total = w.sum(1)
    supported = total > 0
    flow = fallback.copy()
    pred = anchor_flow[idx[supported]]                                     # (s, k, 3)
    if rotations is not None:
        rel = points[supported, None, :] - anchors[idx[supported]]
        pred = pred + np.einsum("skij,skj->ski", rotations[idx[supported]] - np.eye(3), rel)
    flow[supported] = np.einsum("nk,nkd->nd", w[supported] / total[supported, None], pred)
    return flow, supported


def consistent(p: F64, q: F64, k: int = 8, radius: float = 0.25, tol: float = 0.03, rel: float = 0.15,
               min_ratio: float = 0.5, rounds: int = 2) -> NDArray[np.bool_]:
    """Which correspondences p_i -> q_i are locally consistent with their neighbours: (K, 3), (K, 3) -> (K,) bool.

    A deformation that does not tear or stretch much keeps short distances: for a correct pair (a, b) of nearby
    correspondences, | |p_a - p_b| - |q_a - q_b| | < tol + rel |p_a - p_b|. A correspondence is kept when at
    least ``min_ratio`` of its (up to k) kept neighbours within ``radius`` in the source agree with it, and at
    least 2 do; repeated ``rounds`` times so outliers stop voting. Wrong matches, which jump to unrelated
    parts of the target, disagree with nearly all of their neighbours (our addition; the official code keeps
    every mutual match above the threshold; GraphSCNet learns this test)."""
    n = len(p)
    keep = np.ones(n, dtype=bool)
    if n < 3:
        return keep
    kk = min(k + 1, n)
    d, nn = cKDTree(p).query(p, k=kk)
    d, nn = d[:, 1:], nn[:, 1:]                                            # (K, k) without self
    dq = np.linalg.norm(q[nn] - q[:, None, :], axis=2)
    agree = np.abs(dq - d) < tol + rel * d                                 # (K, k)
    near = d < radius
    for _ in range(rounds):
        voters = near & keep[nn]
        good = (agree & voters).sum(1)
        keep = keep & (good >= 2) & (good >= min_ratio * np.maximum(voters.sum(1), 1))
    return keep


def refine_anchors(p: F64, q: F64, conf: F64, neighbours: int = 32, sigma: float = 0.12, cut: float = 0.08,
                   rounds: int = 4) -> tuple[F64, NDArray[np.bool_], F64, F64]:
    """Sub-superpoint anchor positions from the local motion around each anchor: (K, 3), (K, 3), (K,) ->
    refined q (K, 3), keep (K,) bool, and each anchor's local motion R (K, 3, 3), t (K, 3).

    A superpoint correspondence is only as precise as the 5 cm superpoint grid: a right match lands up to half a
    spacing from the true position (on 4DMatch-like training-range pairs, after the consistency filter, 30 % of
    the matches lie within 4 cm and 46 % within 8 cm: bench/nonrigid_tuning.py). A smooth deformation is locally
    rigid, so each anchor's own motion is fitted, by weighted Kabsch, to its ``neighbours`` nearest anchors
    (Gaussian weight of width ``sigma`` in the source, times the plan confidence), and refitted ``rounds`` times
    without the neighbours the fit misses by more than ``cut``;
    the anchor's target becomes R p + t, which averages the grid error of many matches. An anchor that its own
    local motion misses by more than ``cut`` disagrees with its neighbourhood and is dropped. (GeoTransformer
    and Lepard refine with learned point-level matching inside matched patches; our backbone has no point-level
    features, so this geometric step stands in for it.)"""
    n = len(p)
    if n < 4:
        return q.copy(), np.ones(n, dtype=bool), np.tile(np.eye(3), (n, 1, 1)), q - p
    k = min(neighbours, n)
    d, nn = cKDTree(p).query(p, k=k)
    prior = np.exp(-d ** 2 / (2 * sigma ** 2)) * np.maximum(conf[nn], 1e-6)
    pn, qn, w = p[nn], q[nn], prior
    for r in range(rounds + 1):
        rot, t = batched_kabsch(pn, qn, w)
        if r < rounds:
            miss = np.linalg.norm(np.einsum("nij,nkj->nki", rot, pn) + t[:, None] - qn, axis=2)
            w = prior * (miss < cut)
    refined = np.einsum("nij,nj->ni", rot, p) + t
    keep = np.linalg.norm(refined - q, axis=1) < cut
    return refined, keep, rot, t


@dataclass
class NonRigidResult:
    correspondences: F64                 # (K, 3) [source index, target index, confidence] (input indices)
    flow: NDArray[np.float32]            # (n, 3) per uploaded source point: p + flow = its position in the target
    flow_support: NDArray[np.bool_]      # (n,) True where anchors were within max_anchor_distance
    transformation: F64                  # (4, 4) best-fit rigid part, source -> target
    rigid_inlier_ratio: float            # share of correspondences the rigid part explains (1 = no deformation)
    num_steps: int
    seed: int
    num_superpoints: dict[str, int]
    timings_ms: dict[str, float] = field(default_factory=dict)
    warped_source: F64 | None = None     # (n, 3) source + flow, when the caller asks for it


class NonRigidPipeline:
    """Loaded once per process; ``register`` is thread-safe (ORT sessions are)."""

    def __init__(self, manifest: ModelManifest, threads: int) -> None:
        self.manifest = manifest.require_variant("nonrigid")
        self.config = manifest.config
        self.flow_cfg = {**FLOW_DEFAULTS, **self.config.get("flow", {})}
        self.backbone = manifest.open_graph("backbone", threads)
        self.denoiser = manifest.open_graph("denoiser", threads)
        self.one_shot = False        # True: the backbone's one-shot plan instead of the DDIM loop (bench/one_shot.py)

    @classmethod
    def load(cls, model_dir: Path | str, threads: int = 2) -> "NonRigidPipeline":
        return cls(ModelManifest.load(Path(model_dir)), threads)

    def plan(self, src: CloudInputs, ref: CloudInputs, num_steps: int | None, seed: int,
             tick: Progress, timer: _Timer) -> tuple[NDArray[np.float32], int]:
        """Backbone once, then the DDIM chain: -> last x0_pred (N, M), S."""
        tick("backbone", 0, 1)
        with timer("backbone"):
            bb = self.backbone.run(**backbone_feed(src, ref))
        if self.one_shot:
            return one_shot_plan(bb["src_feats"], bb["ref_feats"], ONE_SHOT_TEMPERATURE), 0
        schedule = DdimSchedule.from_manifest(self.manifest.data["schedule"], num_steps)
        feats = {"src_feats": bb["src_feats"], "ref_feats": bb["ref_feats"],
                 "src_points_c": src.points_c, "ref_points_c": ref.points_c}
        tick("denoise", 0, schedule.num_steps)
        with timer("denoise"):
            res = sample(self.denoiser, schedule, feats, (len(src.points_c), len(ref.points_c)),
                         np.random.default_rng([seed, 0]), float(self.config["matching"]["noise_scale"]),
                         lambda i, n: tick("denoise", i, n), noise=self.config["matching"].get("noise", "rigid"))
        return res.x0_pred, schedule.num_steps

    def register(self, source: NDArray[np.floating], target: NDArray[np.floating], *, num_steps: int | None = None,
                 seed: int = 0, match_threshold: float | None = None,
                 progress: Progress | None = None) -> NonRigidResult:
        """(n, 3), (m, 3) metres -> NonRigidResult; ``flow`` has one row per uploaded source point."""
        timer = _Timer()
        tick: Progress = progress or (lambda stage, done, total: None)
        tick("preprocess", 0, 1)
        src64, ref64 = np.asarray(source, np.float64), np.asarray(target, np.float64)
        c_src, c_ref = src64.mean(0), ref64.mean(0)
        with timer("preprocess"):
            src = prepare_checked(src64 - c_src, self.config["preprocess"], "source")
            ref = prepare_checked(ref64 - c_ref, self.config["preprocess"], "target")
        x0, steps = self.plan(src, ref, num_steps, seed, tick, timer)
        thr = float(self.flow_cfg["match_threshold"] if match_threshold is None else match_threshold)
        tick("flow", 0, 1)
        with timer("flow"):
            corr = extract_correspondences(x0, thr)                       # mutual maxima above the threshold
            si, ri = corr[:, 0].astype(np.int64), corr[:, 1].astype(np.int64)
            p = src.points_c[si].astype(np.float64)
            q = ref.points_c[ri].astype(np.float64) + (c_ref - c_src)      # target anchors in source-centred frame
            if self.flow_cfg["consistency"]:
                ok = consistent(p, q)
                corr, p, q = corr[ok], p[ok], q[ok]
            src_tree, ref_tree = cKDTree(src.points_f), cKDTree(ref.points_f)
            src_f = _fine_index(src, corr[:, 0], src_tree)
            rot = None
            if self.flow_cfg["refine"]:
                fc = self.flow_cfg
                p = src.points_f[src_f].astype(np.float64)        # the source point the answer reports
                q, ok, rot, _ = refine_anchors(p, q, corr[:, 2], int(fc["refine_neighbours"]),
                                               float(fc["refine_sigma"]), float(fc["refine_cut"]),
                                               int(fc["refine_rounds"]))
                corr, p, q, src_f, rot = corr[ok], p[ok], q[ok], src_f[ok], rot[ok]
                ref_f = ref_tree.query(q - (c_ref - c_src))[1]   # the target point nearest the refined anchor
            else:
                ref_f = _fine_index(ref, corr[:, 1], ref_tree)
            if len(corr) >= 3:
                rr = ransac_rigid(p, q, corr[:, 2], float(self.config["pose"]["inlier_threshold"]), RIGID_ITERATIONS,
                                  np.random.default_rng([seed, 1]))
                rigid_c, rigid_ratio = rr.transform_src_to_ref, float(rr.inlier_mask.mean())
            else:
                rigid_c, rigid_ratio = make_transform(np.eye(3), c_ref - c_src), 0.0
            pts = src64 - c_src
            flow, supported = interpolate_flow(pts, p, q - p, int(self.flow_cfg["knn"]),
                                               float(self.flow_cfg["max_anchor_distance"]),
                                               apply_transform(rigid_c, pts) - pts, rot)
            src_idx, ref_idx = _uploaded_index(src, src_f), _uploaded_index(ref, ref_f)
        eye = np.eye(3)
        # rigid_c maps source-centred points to target points minus c_src: undo both shifts
        transformation = make_transform(eye, c_src) @ rigid_c @ make_transform(eye, -c_src)
        timer.ms["total"] = round(sum(timer.ms.values()), 2)
        return NonRigidResult(
            correspondences=np.stack([src_idx.astype(np.float64), ref_idx.astype(np.float64), corr[:, 2]], 1)
            if len(corr) else np.zeros((0, 3)),
            flow=flow.astype(np.float32), flow_support=supported, transformation=transformation,
            rigid_inlier_ratio=rigid_ratio, num_steps=steps, seed=seed,
            num_superpoints={"source": len(src.points_c), "target": len(ref.points_c)}, timings_ms=timer.ms)

    def info(self) -> dict[str, Any]:
        return self.manifest.info()
