"""DiffReg = Backbone (once per pair) + DenoiserStep g_theta (looped by the sampler) + a single-pass matching
head used only as a training loss (L_M of the paper; the official code does not use it at inference)."""
from __future__ import annotations

import math

import torch
from torch import nn

from models.backbone import Backbone
from models.config import DiffRegConfig
from models.denoiser import DenoiserStep
from models.sinkhorn import sinkhorn_plan


class SinglePassHead(nn.Module):
    """Feature-similarity Sinkhorn plan: src_feats (N, d), ref_feats (M, d) -> (N, M)."""

    def __init__(self, dim: int, iters: int, init_bin_score: float) -> None:
        super().__init__()
        self.proj = nn.Linear(dim, dim, bias=False)
        self.bin_score = nn.Parameter(torch.tensor(float(init_bin_score)))
        self.iters, self.dim = iters, dim

    def scores(self, fs: torch.Tensor, fr: torch.Tensor) -> torch.Tensor:
        """Similarity logits (N, M)."""
        return self.proj(fs) @ self.proj(fr).transpose(0, 1) / math.sqrt(self.dim)

    def forward(self, fs: torch.Tensor, fr: torch.Tensor) -> torch.Tensor:
        return sinkhorn_plan(self.scores(fs, fr), self.bin_score, self.iters)


class DiffReg(nn.Module):
    def __init__(self, cfg: DiffRegConfig) -> None:
        super().__init__()
        b, d, m = cfg.backbone, cfg.denoiser, cfg.matching
        if d.feat_dim != b.feat_dim or d.feat_dim % 6 or d.feat_dim % d.num_heads:
            raise ValueError("feat_dim must match across backbone/denoiser and be divisible by 6 and heads")
        self.backbone = Backbone(b.patch_feat_dim, b.point_feat_dim, b.hidden_dim, b.feat_dim, b.num_heads,
                                 b.blocks, b.rel_dim, b.rel_freqs, b.rel_sigma, b.rel_signed)
        self.denoiser = DenoiserStep(d.feat_dim, d.num_heads, d.blocks, d.rope_voxel, d.time_embed_dim,
                                     m.sinkhorn_iterations, m.init_bin_score, m.power_iterations, m.noise)
        self.single_pass = SinglePassHead(b.feat_dim, m.sinkhorn_iterations, m.init_bin_score)
