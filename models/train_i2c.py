"""Train the image-to-cloud (2D-3D) Diff-Reg model on CPU from procedural RGB-D samples (issue #5).

    python -m models.train_i2c --threads 1                   # cache, train, checkpoint
    python -m models.train_i2c --threads 1 --resume          # continue from runs/i2c/last.pt
    python -m models.train_i2c --init runs/i2c/last.pt       # warm start from an i2c checkpoint (fresh optimiser)

``--init`` takes a pc2pc checkpoint (default: models/checkpoints/diffreg-pc2pc-0.2.0.pt; its point encoder,
geometric embedding and geometric self-attention layers are copied into the cloud branch) or an i2c one (all
weights). ``--init none`` trains everything from scratch.

One step = one sample: backbone once, E_0 from the GT patch <-> superpoint matches, t ~ U{0..T-1},
E_t = sqrt(a_t) E_0 + sqrt(1 - a_t) n with plain Gaussian n (official 2D-3D RGB-D V2), g_theta predicts E_0
(x0 prediction). Loss = focal(x0_pred, E_0) + focal(single-pass plan, E_0) (paper: L_simple + L_M)
+ nce_weight * (dual-softmax NCE of g_theta's logits + of the single-pass logits) (our addition, as in the
3-D model: the focal loss alone trains descriptors slowly) + aux_weight * (L1 of each patch's log-depth and
of its matched superpoint's invariant shape features, from a linear head on the fused patch features; a
training-only signal that the image branch, trained from scratch, must learn some geometry to match a
purely geometric cloud; in a 600-step A/B it neither helped nor hurt the NCE curve).

The warm-started point encoder and geometric embedding are frozen by default (``--train-points`` trains
them): their inputs are rotation invariant and they were trained on the same procedural rooms, and their
backward pass was about half of a step on one core. The geometric self-attention layers copied from pc2pc
stay trainable.

Validation: DDIM (x_T ~ N(0, I), eta = 0) with S = 1 and S = 10 on fixed samples from training-range seeds
that training never sees, correspondences = union of row / column maxima of the last x0_pred, then a NumPy
PnP-RANSAC (6-point DLT hypotheses, Gauss-Newton refinement on the inliers). Metrics as 2D3D-MATR:
registration recall (RMSE over the cloud points under T_gt vs T_est < 0.1 m), RRE, RTE, and the inlier ratio
of the correspondences (GT patch point within ``gt_radius`` of its superpoint).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from models.config import I2CConfig, i2c_config, tiny_i2c_config
from models.data.i2c_dataset import I2CSample, I2CSampler, build_cache
from models.data.rgbd import TRAIN_SEEDS
from models.diffusion import ddim_step
from models.i2c import DiffRegI2C, image_tensor
from models.losses import matching_nce
from models.schedule import alpha_bar_schedule, inference_timesteps
from models.sinkhorn import sinkhorn_plan
from models.train import add_run_args, final_checkpoint, load_model as load_variant, optimizer_step, \
    publish_checkpoint, save_checkpoint, update_ema, warmup_cosine_lr  # shared with the 3-D variants
from service.pipeline.pose import extract_correspondences, rotation_error_deg

ROOT = Path(__file__).resolve().parents[1]
PC2PC = ROOT / "models" / "checkpoints" / "diffreg-pc2pc-0.2.0.pt"
VAL_SEEDS = range(TRAIN_SEEDS.stop - 1000, TRAIN_SEEDS.stop - 1000 + 20)   # training range, never trained on
RR_RMSE = 0.1                                                              # m, 2D3D-MATR registration recall


# ----------------------------------------------------------------------------------------------------------
# Tensors and the training step
# ----------------------------------------------------------------------------------------------------------


def sample_tensors(s: I2CSample) -> dict[str, torch.Tensor]:
    """NumPy sample -> the backbone / denoiser inputs and E_0 (P, M)."""
    c = s.cloud
    p, m = len(s.img_pixels), len(c.points_c)
    gt = torch.zeros(p, m)
    matches = torch.from_numpy(s.matches.astype(np.int64)).reshape(-1, 2)
    if len(matches):
        gt[matches[:, 0], matches[:, 1]] = 1.0
    return {"image": image_tensor(s.image), "img_pixels": torch.from_numpy(s.img_pixels),
            "cloud_patch": torch.from_numpy(c.patch_feats), "cloud_point": torch.from_numpy(c.point_feats),
            "cloud_xyz": torch.from_numpy(c.points_c), "cloud_normals": torch.from_numpy(c.normals_c),
            "gt": gt, "matches": matches, "img_points": torch.from_numpy(s.img_points.astype(np.float32)),
            **({} if c.patch_colors is None else {"cloud_colors": torch.from_numpy(c.patch_colors)})}


def backbone_args(b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """The backbone's positional arguments, in the order of export.export_i2c.BACKBONE_INPUTS."""
    keys = ("image", "img_pixels", "cloud_patch", "cloud_point", "cloud_xyz", "cloud_normals")
    return tuple(b[k] for k in keys) + ((b["cloud_colors"],) if "cloud_colors" in b else ())


def set_mode(model: DiffRegI2C, train: bool, freeze_points: bool) -> None:
    """train()/eval(), keeping the frozen point encoder in eval mode (its BatchNorm on running statistics)."""
    model.train(train)
    if freeze_points:
        model.backbone.encoder.eval()


def freeze_point_branch(model: DiffRegI2C) -> None:
    """No gradients for the warm-started point encoder and geometric embedding (their inputs are rotation
    invariant and already trained on the same rooms; it halves the step time on one core)."""
    for mod in (model.backbone.encoder, model.backbone.geo):
        for p in mod.parameters():
            p.requires_grad_(False)


def dense_focal_loss(plan: torch.Tensor, gt: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """``models.losses.focal_loss`` (same value) written with masks instead of boolean indexing: the
    nonzero / index kernels of the indexed form cost 40 ms per step at 300 x 512 on one core."""
    p = plan.clamp(1e-6, 1 - 1e-6)
    pos = (gt > 0.5).to(p.dtype)
    n_pos = pos.sum()
    n_neg = pos.numel() - n_pos
    loss_pos = (pos * (-alpha * (1 - p) ** gamma * torch.log(p))).sum() / n_pos.clamp_min(1.0)
    loss_neg = ((1 - pos) * (-alpha * p ** gamma * torch.log(1 - p))).sum() / n_neg.clamp_min(1.0)
    return loss_pos + loss_neg


def aux_loss(pred: torch.Tensor, b: dict[str, torch.Tensor]) -> torch.Tensor:
    """Geometry the image branch must infer to match a purely geometric cloud, as dense supervision:
    pred (P, 5) -> L1 of the patch log-depth (patches with GT depth) + L1 of the matched superpoint's
    rotation-invariant shape features (``point_feats``: linearity, planarity, scattering, spread)."""
    z = b["img_points"][:, 2]
    ok = torch.isfinite(z)
    l_depth = (pred[ok, 0] - torch.log(z[ok])).abs().mean() if bool(ok.any()) else pred.sum() * 0.0
    m = b["matches"]
    if len(m) == 0:
        return l_depth
    l_shape = (pred[m[:, 0], 1:] - b["cloud_point"][m[:, 1]]).abs().mean()
    return l_depth + l_shape


class I2CTrainStep(nn.Module):
    """The whole training forward: -> (loss, parts)."""

    def __init__(self, model: DiffRegI2C, alpha_bar: np.ndarray, nce_weight: float, aux_weight: float = 0.0) -> None:
        super().__init__()
        self.model, self.alpha_bar, self.nce_weight, self.aux_weight = model, alpha_bar, nce_weight, aux_weight

    def forward(self, b: dict[str, torch.Tensor], t: int, g: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        m = self.model
        fi, fc = m.backbone(*backbone_args(b))
        gt = b["gt"]
        a = float(self.alpha_bar[t])
        x_t = math.sqrt(a) * gt + math.sqrt(1.0 - a) * torch.randn(gt.shape, generator=g)
        scores = m.denoiser.scores(x_t, torch.tensor([float(t)]), fi, fc, b["img_pixels"], b["cloud_xyz"])
        x0 = sinkhorn_plan(scores, m.denoiser.bin_score, m.denoiser.iters)
        l_diff = dense_focal_loss(x0, gt)
        l_dnce = matching_nce(scores, b["matches"])
        s_scores = m.single_pass.scores(fi, fc)
        l_single = dense_focal_loss(sinkhorn_plan(s_scores, m.single_pass.bin_score, m.single_pass.iters), gt)
        l_nce = matching_nce(s_scores, b["matches"])
        loss = l_diff + l_single + self.nce_weight * (l_dnce + l_nce)
        parts = {"l_diff": l_diff.item(), "l_single": l_single.item(), "l_nce": l_nce.item(), "l_dnce": l_dnce.item()}
        if self.aux_weight > 0:
            l_aux = aux_loss(m.aux(fi), b)
            loss = loss + self.aux_weight * l_aux
            parts["l_aux"] = l_aux.item()
        return loss, parts


# ----------------------------------------------------------------------------------------------------------
# Inference (torch reference) and PnP
# ----------------------------------------------------------------------------------------------------------


@torch.no_grad()
def final_plan(model: DiffRegI2C, s: I2CSample, cfg: I2CConfig, num_steps: int, seed: int = 0) -> np.ndarray:
    """DDIM from x_T ~ N(0, I) (eta = 0): sample -> the last x0_pred (P, M)."""
    b = sample_tensors(s)
    fi, fc = model.backbone(*backbone_args(b))
    d = cfg.diffusion
    ab = alpha_bar_schedule(d.num_train_timesteps, d.beta_schedule, d.cosine_s)
    ts = inference_timesteps(num_steps, d.num_train_timesteps)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(tuple(b["gt"].shape), generator=g)
    x0 = x
    for t, t_prev in zip(ts[:-1], ts[1:]):
        x0 = model.denoiser(x, torch.tensor([float(t)]), fi, fc, b["img_pixels"], b["cloud_xyz"])
        x = ddim_step(ab, int(t), int(t_prev), x, x0, d.eta)
    return x0.numpy()


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) -> rotation (3, 3)."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def reprojection_errors(R: np.ndarray, t: np.ndarray, pts: np.ndarray, pix: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel errors of cloud points projected with (R, t): R (B, 3, 3), t (B, 3), pts (n, 3), pix (n, 2)
    -> (B, n); points behind the camera get +inf."""
    pc = np.einsum("bij,nj->bni", R, pts) + t[:, None, :]                  # (B, n, 3)
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[..., 0] / z + K[0, 2]
        v = K[1, 1] * pc[..., 1] / z + K[1, 2]
    err = np.hypot(u - pix[None, :, 0], v - pix[None, :, 1])
    return np.where(z > 1e-3, err, np.inf)


def _dlt_poses(pts: np.ndarray, rays: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Calibrated 6-point DLT for each row of idx (B, 6): -> R (B, 3, 3), t (B, 3).

    The 3-D points are centred and scaled first (Hartley normalisation); the sign of P is fixed by
    det(P[:, :3]) > 0, which puts the points in front of the camera.
    """
    c = pts.mean(0)
    sc = float(np.sqrt(((pts - c) ** 2).sum(1).mean())) + 1e-12
    xn = (pts - c) / sc
    X = np.concatenate([xn[idx], np.ones(idx.shape + (1,))], axis=2)      # (B, 6, 4)
    x, y = rays[idx, 0], rays[idx, 1]                                      # (B, 6)
    z4 = np.zeros_like(X)
    r1 = np.concatenate([X, z4, -x[..., None] * X], axis=2)                # (B, 6, 12)
    r2 = np.concatenate([z4, X, -y[..., None] * X], axis=2)
    A = np.concatenate([r1, r2], axis=1)                                   # (B, 12, 12)
    P = np.linalg.svd(A)[2][:, -1].reshape(-1, 3, 4)                       # (B, 3, 4)
    P = P * np.sign(np.linalg.det(P[:, :, :3]))[:, None, None]
    U, S, Vt = np.linalg.svd(P[:, :, :3])
    D = np.ones((len(P), 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))                               # reflection fix (degenerate P only)
    R = (U * D[:, None, :]) @ Vt
    scale = S.mean(axis=1)                                                 # (B,)
    with np.errstate(divide="ignore", invalid="ignore"):                  # degenerate samples: NaN, dropped
        t_n = P[:, :, 3] / scale[:, None]                                  # translation of the normalised frame
    # undo the normalisation: x ~ R (X - c) / sc + t_n  ->  R X + (sc t_n - R c), up to the scale sc
    t = sc * t_n - np.einsum("bij,j->bi", R, c)
    return R, t


def refine_pose(R: np.ndarray, t: np.ndarray, pts: np.ndarray, pix: np.ndarray, K: np.ndarray,
                iterations: int, huber: float) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton (Levenberg damping, Huber weights) on the reprojection error: -> R (3, 3), t (3,)."""
    for _ in range(iterations):
        pc = pts @ R.T + t                                                 # (n, 3)
        z = np.maximum(pc[:, 2], 1e-3)
        u = K[0, 0] * pc[:, 0] / z + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z + K[1, 2]
        r = np.stack([u - pix[:, 0], v - pix[:, 1]], axis=1)               # (n, 2)
        e = np.linalg.norm(r, axis=1)
        w = np.where(e < huber, 1.0, huber / np.maximum(e, 1e-12))
        dpi = np.zeros((len(pts), 2, 3))
        dpi[:, 0, 0] = K[0, 0] / z
        dpi[:, 0, 2] = -K[0, 0] * pc[:, 0] / z ** 2
        dpi[:, 1, 1] = K[1, 1] / z
        dpi[:, 1, 2] = -K[1, 1] * pc[:, 1] / z ** 2
        skew = np.zeros((len(pts), 3, 3))                                  # -[p]x: d(w x p)/dw
        skew[:, 0, 1], skew[:, 0, 2] = pc[:, 2], -pc[:, 1]
        skew[:, 1, 0], skew[:, 1, 2] = -pc[:, 2], pc[:, 0]
        skew[:, 2, 0], skew[:, 2, 1] = pc[:, 1], -pc[:, 0]
        J = np.concatenate([dpi @ skew, dpi], axis=2)                      # (n, 2, 6)
        H = np.einsum("n,nai,naj->ij", w, J, J)
        g = np.einsum("n,nai,na->i", w, J, r)
        delta = -np.linalg.solve(H + 1e-6 * np.trace(H) * np.eye(6) + 1e-12 * np.eye(6), g)
        dR = _rodrigues(delta[:3])
        R, t = dR @ R, dR @ t + delta[3:]
        if np.linalg.norm(delta) < 1e-9:
            break
    return R, t


def pnp_ransac(pix: np.ndarray, pts: np.ndarray, K: np.ndarray, weights: np.ndarray, threshold: float,
               iterations: int, refine_iterations: int, rng: np.random.Generator
               ) -> tuple[np.ndarray | None, np.ndarray]:
    """Camera pose from 2-D / 3-D correspondences: pix (n, 2), pts (n, 3) cloud frame, weights (n,) ->
    (T_cloud_to_camera (4, 4) or None if n < 6 or no hypothesis, inlier mask (n,)).

    Hypotheses: 6-point calibrated DLT on samples drawn in proportion to the weights (Gumbel top-k);
    the best by inlier count is refined on its inliers, inliers re-selected, refined again.
    """
    n = len(pts)
    if n < 6:
        return None, np.zeros(n, dtype=bool)
    pts = pts.astype(np.float64)
    rays = (np.linalg.inv(K) @ np.concatenate([pix, np.ones((n, 1))], axis=1).T).T[:, :2]
    logw = np.log(np.maximum(weights, 1e-12))
    best_count, best = -1, None
    for start in range(0, iterations, 500):
        b = min(500, iterations - start)
        keys = logw[None, :] - np.log(-np.log(rng.random((b, n))))        # Gumbel top-6 = weighted sampling
        idx = np.argpartition(-keys, 5, axis=1)[:, :6]
        R, t = _dlt_poses(pts, rays, idx)
        ok = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
        if not ok.any():
            continue
        err = reprojection_errors(R[ok], t[ok], pts, pix, K)
        counts = (err < threshold).sum(1)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count, best = int(counts[k]), (R[ok][k], t[ok][k])
    if best is None or best_count < 6:
        return None, np.zeros(n, dtype=bool)
    R, t = best
    inl = reprojection_errors(R[None], t[None], pts, pix, K)[0] < threshold
    for _ in range(3):
        R, t = refine_pose(R, t, pts[inl], pix[inl], K, refine_iterations, threshold)
        new = reprojection_errors(R[None], t[None], pts, pix, K)[0] < threshold
        if new.sum() < 6 or np.array_equal(new, inl):
            break
        inl = new
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T, inl


def register_sample(model: DiffRegI2C, s: I2CSample, cfg: I2CConfig, num_steps: int, seed: int = 0,
                    plan: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray]:
    """Torch reference inference: sample -> (T_cloud_to_camera or None, correspondences (K, 3) [patch, point, conf])."""
    plan = final_plan(model, s, cfg, num_steps, seed) if plan is None else plan
    corr = extract_correspondences(plan, cfg.pose.min_confidence)
    i, j = corr[:, 0].astype(int), corr[:, 1].astype(int)
    thr = cfg.pose.reprojection_px * s.image.shape[1] / cfg.image.width
    T, _ = pnp_ransac(s.img_pixels[i].astype(np.float64), s.cloud.points_c[j], s.K, corr[:, 2], thr,
                      cfg.pose.ransac_iterations, cfg.pose.refine_iterations, np.random.default_rng(seed))
    return T, corr


def registration_metrics(T_est: np.ndarray | None, s: I2CSample) -> dict[str, float]:
    """RMSE over the cloud points, RRE (deg), RTE (m); a failed PnP counts as identity."""
    T = np.eye(4) if T_est is None else T_est
    p = s.metric_points.astype(np.float64)
    gt, est = p @ s.T_cloud_to_camera[:3, :3].T + s.T_cloud_to_camera[:3, 3], p @ T[:3, :3].T + T[:3, 3]
    rmse = float(np.sqrt(((gt - est) ** 2).sum(1).mean()))
    return {"rmse": rmse, "rre": rotation_error_deg(T[:3, :3], s.T_cloud_to_camera[:3, :3]),
            "rte": float(np.linalg.norm(T[:3, 3] - s.T_cloud_to_camera[:3, 3]))}


def inlier_ratio(corr: np.ndarray, s: I2CSample, radius: float) -> float:
    """Share of correspondences whose GT patch point lies within radius of the superpoint (patches without
    GT depth are left out)."""
    if len(corr) == 0:
        return 0.0
    i, j = corr[:, 0].astype(int), corr[:, 1].astype(int)
    X = s.img_points[i].astype(np.float64)
    known = np.isfinite(X).all(1)
    if not known.any():
        return 0.0
    T = s.T_cloud_to_camera
    q = s.cloud.points_c[j].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return float((np.linalg.norm(X[known] - q[known], axis=1) < radius).mean())


def evaluate(model: DiffRegI2C, samples: list[I2CSample], cfg: I2CConfig, steps: tuple[int, ...] = (1, 10),
             freeze_points: bool = True) -> dict[str, float]:
    """RR (RMSE < 0.1 m), median RRE / RTE, RRE / RTE over the registered samples, IR, per DDIM step count."""
    was_training = model.training
    model.eval()
    out: dict[str, float] = {}
    for S in steps:
        res, irs, top, ncorr = [], [], [], []
        for s in samples:
            plan = final_plan(model, s, cfg, S)
            T, corr = register_sample(model, s, cfg, S, plan=plan)
            res.append(registration_metrics(T, s))
            irs.append(inlier_ratio(corr, s, cfg.matching.gt_radius))
            # threshold-free progress signal: the 50 most confident row / column maxima, whatever their mass
            top.append(inlier_ratio(extract_correspondences(plan, 0.0)[:50], s, cfg.matching.gt_radius))
            ncorr.append(len(corr))
        ok = [r["rmse"] < RR_RMSE for r in res]
        good = [r for r, o in zip(res, ok) if o]
        out.update({f"S{S}_rr": float(np.mean(ok)), f"S{S}_ir": float(np.mean(irs)), f"S{S}_ir_top50": float(np.mean(top)),
                    f"S{S}_median_rre": float(np.median([r["rre"] for r in res])),
                    f"S{S}_median_rte": float(np.median([r["rte"] for r in res])),
                    f"S{S}_rre_ok": float(np.mean([r["rre"] for r in good])) if good else float("nan"),
                    f"S{S}_rte_ok": float(np.mean([r["rte"] for r in good])) if good else float("nan"),
                    f"S{S}_median_corr": float(np.median(ncorr))})
    set_mode(model, was_training, freeze_points)
    return out


# ----------------------------------------------------------------------------------------------------------
# Checkpoints and the CLI
# ----------------------------------------------------------------------------------------------------------


def load_model(checkpoint: Path) -> tuple[DiffRegI2C, I2CConfig]:
    """Checkpoint -> (model in eval mode, config)."""
    return load_variant(checkpoint, I2CConfig, DiffRegI2C)


def init_weights(model: DiffRegI2C, path: Path) -> str:
    """--init: a pc2pc checkpoint warm-starts the cloud branch, an i2c checkpoint gives all weights."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if ck["config"].get("variant") == "i2c":
        missing, unexpected = model.load_state_dict(ck["model"], strict=False)
        new = [k for k in missing if not k.startswith("backbone.color.")]
        if new or unexpected:
            raise SystemExit(f"--init {path}: its weights do not fit this model (missing {new[:4]}, "
                             f"unexpected {unexpected[:4]})")
        return f"all weights from {path.name}" + (" (colour encoder fresh)" if missing else "")
    copied = model.warm_start_points(ck["model"], tuple(ck["config"]["backbone"]["blocks"]))
    return f"{len(copied)} point-branch tensors from {path.name}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--name", default="i2c", help="run folder under runs/")
    ap.add_argument("--steps", type=int, default=9000)
    ap.add_argument("--samples", type=int, default=3000, help="training samples (seeds 0 .. samples-1)")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=200, help="linear LR warm-up steps")
    ap.add_argument("--nce-weight", type=float, default=1.0)
    ap.add_argument("--aux-weight", type=float, default=1.0, help="weight of the depth / shape auxiliary loss")
    ap.add_argument("--val-every", type=int, default=1500)
    ap.add_argument("--val-samples", type=int, default=20)
    ap.add_argument("--init", default=str(PC2PC), help="pc2pc or i2c checkpoint, or 'none'")
    ap.add_argument("--train-points", action="store_true",
                    help="also train the warm-started point encoder and geometric embedding (about 2x slower)")
    ap.add_argument("--cloud-color", action="store_true",
                    help="use the cloud's colours (fusion.cloud_color): the model then needs a coloured cloud")
    ap.add_argument("--version", default=None, help="model version written into the checkpoint and its name")
    add_run_args(ap, "building the sample cache")
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads or (os.cpu_count() or 1))
    torch.set_flush_denormal(True)                 # tiny Sinkhorn probabilities: denormals made steps 3x slower
    cfg = tiny_i2c_config() if args.tiny else i2c_config()
    if args.cloud_color:
        cfg = dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion, cloud_color=True))
    if args.version:
        cfg = dataclasses.replace(cfg, version=args.version)
    freeze = not args.train_points
    run_dir = ROOT / "runs" / args.name
    final = final_checkpoint(args.out, cfg, args.overwrite)
    im = cfg.image
    files = build_cache(range(TRAIN_SEEDS.start, TRAIN_SEEDS.start + args.samples), im.width, im.height, im.stride,
                        cfg.matching.gt_radius, cfg.preprocess, args.cache / "i2c-train", workers=args.workers,
                        desc="training samples")
    vfiles = build_cache(VAL_SEEDS[:args.val_samples], im.width, im.height, im.stride, cfg.matching.gt_radius,
                         cfg.preprocess, args.cache / "i2c-val", workers=args.workers, desc="validation samples")
    train = I2CSampler(files)
    vs = I2CSampler(vfiles)
    if cfg.fusion.cloud_color and any(x.get(0, None).cloud.patch_colors is None for x in (train, vs)):
        raise SystemExit(f"--cloud-color: the sample cache under {args.cache} predates cloud colours; delete its "
                         "i2c-train / i2c-val folders (they are rebuilt with colours)")
    vrng = np.random.default_rng(0)                # fixed random cloud frames, unjittered images
    val = [vs.get(i, vrng, jitter=False) for i in range(len(vs))]

    torch.manual_seed(0)
    model = DiffRegI2C(cfg)
    start, last = 0, run_dir / "last.pt"
    resuming = args.resume and last.exists()
    if args.init.lower() != "none" and not resuming:
        print(f"init: {init_weights(model, Path(args.init))}")
    if freeze:
        freeze_point_branch(model)
    # fused: the per-parameter AdamW loop cost ~100 ms per step on one core
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=args.lr, weight_decay=1e-4,
                            fused=True)
    if resuming:
        ck = torch.load(last, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        start = int(ck["step"])
    set_mode(model, True, freeze)
    ab = alpha_bar_schedule(cfg.diffusion.num_train_timesteps, cfg.diffusion.beta_schedule, cfg.diffusion.cosine_s)
    step_mod = I2CTrainStep(model, ab, args.nce_weight, args.aux_weight)

    def lr_at(s: int) -> float:
        return warmup_cosine_lr(s, args.lr, args.warmup, args.steps)

    rng = np.random.default_rng(start)
    g = torch.Generator().manual_seed(start)
    run_dir.mkdir(parents=True, exist_ok=True)
    log = (run_dir / "log.jsonl").open("a")
    bar = tqdm(range(start, args.steps), initial=start, total=args.steps, desc="train", unit="step",
               dynamic_ncols=True, mininterval=5.0)
    ema: dict[str, float] = {}
    t0 = time.time()
    for step in bar:
        for gp in opt.param_groups:
            gp["lr"] = lr_at(step)
        s = train.sample(rng)
        t = int(rng.integers(cfg.diffusion.num_train_timesteps))
        loss, parts = step_mod(sample_tensors(s), t, g)
        optimizer_step(opt, loss, [p for p in model.parameters() if p.requires_grad])
        update_ema(ema, parts)
        bar.set_postfix({k: f"{v:.3f}" for k, v in ema.items()}, refresh=False)
        if (step + 1) % 50 == 0:
            log.write(json.dumps({"step": step + 1, "lr": lr_at(step), "elapsed_s": time.time() - t0, **ema}) + "\n")
            log.flush()
        if (step + 1) % args.ckpt_every == 0 or step + 1 == args.steps:
            save_checkpoint(last, model, opt, step + 1, cfg, {})
        if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
            metrics = evaluate(model, val, cfg, freeze_points=freeze)
            bar.write(f"step {step + 1}: validation {json.dumps({k: round(v, 4) for k, v in metrics.items()})}")
            log.write(json.dumps({"step": step + 1, "val": metrics}) + "\n")
            log.flush()
    publish_checkpoint(last, final)


if __name__ == "__main__":
    main()
