"""g_theta: ONE denoising network evaluation (no loop inside), paper Sec. 3.3 / official ``Pipeline``.

    x_t (N, M) noisy matching matrix  --min-shift, log-Sinkhorn(alpha)-->  conf_t
    conf_t --weighted Procrustes on its strongest entries--> (R_t, t_t) --> warped source superpoints
    [features + time embedding] --interleaved self/cross attention, rotary PE on warped/ref positions-->
    logits <RoPE(W f_i; p~_i), RoPE(W f_j; q_j)> / d  --log-Sinkhorn(alpha)-->  x0_pred (N, M) in [0, 1]

The same learnable dustbin score alpha serves both Sinkhorn projections (as in the official code).
Deviation from the official 3DMatch test config: the warp is live at test time (the official
``max_condition_num: 0`` makes it always identity); that is what makes more steps matter.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from models.geometry import apply_rope, mutual_max_procrustes, rope_cos_sin
from models.layers import AttentionLayer
from models.sinkhorn import sinkhorn_plan


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of training-timestep values: t (1,) float -> (1, dim)."""
    half = dim // 2
    freqs = torch.exp(torch.arange(half, dtype=torch.float32) * (-math.log(10000.0) / half))
    ang = t.reshape(-1, 1).float() * freqs[None, :]
    return torch.cat([torch.cos(ang), torch.sin(ang)], dim=1)


class DenoiserStep(nn.Module):
    """x_t (N, M), t (1,), feats, positions -> x0_pred (N, M), transform_src_to_ref_t (4, 4) (the warp used)."""

    def __init__(self, dim: int, num_heads: int, blocks: tuple[str, ...], rope_voxel: float, time_dim: int,
                 sinkhorn_iterations: int, init_bin_score: float, power_iterations: int,
                 noise: str = "rigid") -> None:
        super().__init__()
        self.noise = noise
        self.dim, self.rope_voxel, self.time_dim = dim, rope_voxel, time_dim
        self.iters, self.power_iterations = sinkhorn_iterations, power_iterations
        self.bin_score = nn.Parameter(torch.tensor(float(init_bin_score)))
        self.time_mlp = nn.Sequential(nn.Linear(time_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.in_proj = nn.Linear(dim, dim)
        self.blocks = tuple(blocks)
        self.layers = nn.ModuleList([AttentionLayer(dim, num_heads) for _ in blocks])
        self.match_proj = nn.Linear(dim, dim, bias=False)                  # shared by both clouds

    def warp(self, x_t: torch.Tensor, src_xyz: torch.Tensor, ref_xyz: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """Pose read off the noisy matrix: (N, M) -> R (3, 3), t (3,). No gradient (a data augmentation)."""
        with torch.no_grad():
            # rigid noise: the official min-shift; deformable noise: sigmoid (paper eq. (4), E~t = Sigmoid(E_t)),
            # at training and at inference alike (the official 4DMatch code skips the sigmoid at inference)
            pre = torch.sigmoid(x_t) if self.noise == "deformable" else x_t - x_t.min()
            conf_t = sinkhorn_plan(pre, self.bin_score.detach(), self.iters)
            return mutual_max_procrustes(conf_t, src_xyz, ref_xyz, self.power_iterations)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, src_feats: torch.Tensor, ref_feats: torch.Tensor,
                src_xyz: torch.Tensor, ref_xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r, tr = self.warp(x_t, src_xyz, ref_xyz)
        src_w = src_xyz @ r.transpose(0, 1) + tr                           # (N, 3) in the ref frame
        temb = self.time_mlp(timestep_embedding(t, self.time_dim))         # (1, d)
        fs = self.in_proj(src_feats) + temb
        fr = self.in_proj(ref_feats) + temb
        pe_s = rope_cos_sin(src_w, self.dim, self.rope_voxel)
        pe_r = rope_cos_sin(ref_xyz, self.dim, self.rope_voxel)
        for kind, layer in zip(self.blocks, self.layers):
            if kind == "self":
                fs = layer(fs, fs, pe_s, pe_s)
                fr = layer(fr, fr, pe_r, pe_r)
            else:
                fs = layer(fs, fr, pe_s, pe_r)
                fr = layer(fr, fs, pe_r, pe_s)
        ms = apply_rope(self.match_proj(fs), *pe_s) / math.sqrt(self.dim)
        mr = apply_rope(self.match_proj(fr), *pe_r) / math.sqrt(self.dim)
        x0 = sinkhorn_plan(ms @ mr.transpose(0, 1), self.bin_score, self.iters)   # (N, M)
        transform = torch.cat([torch.cat([r, tr[:, None]], 1),
                               torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=r.dtype)], 0)
        return x0, transform
