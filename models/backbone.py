"""Backbone: rotation-invariant patch features -> superpoint features, with geometric self- and cross-attention.

Runs once per pair. Inputs come from ``service.pipeline.preprocess.prepare_cloud`` (the same NumPy code in
training and serving). Everything the backbone sees is invariant to rotations of either cloud, so its
features are too: the source may arrive in any frame.
"""
from __future__ import annotations

import torch
from torch import nn

from models.layers import AttentionLayer, DistanceBias


class PatchEncoder(nn.Module):
    """PointNet over each superpoint's neighbourhood: patch (N, k, Fp), point (N, Fs) -> (N, d)."""

    def __init__(self, patch_dim: int, point_dim: int, hidden: int, dim: int) -> None:
        super().__init__()
        self.local = nn.Sequential(nn.Linear(patch_dim, hidden), nn.ReLU(), nn.Linear(hidden, 2 * hidden),
                                   nn.ReLU(), nn.Linear(2 * hidden, 2 * hidden))
        self.head = nn.Sequential(nn.Linear(4 * hidden + point_dim, dim), nn.ReLU(), nn.Linear(dim, dim))

    def forward(self, patch: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
        h = self.local(patch)                                              # (N, k, 2h)
        pooled = torch.cat([h.max(dim=1).values, h.mean(dim=1), point], dim=1)  # (N, 4h + Fs)
        return self.head(pooled)


class Backbone(nn.Module):
    """(src patch, src point feats, src xyz, ref ...) -> src_feats (N, d), ref_feats (M, d)."""

    def __init__(self, patch_dim: int, point_dim: int, hidden: int, dim: int, num_heads: int,
                 blocks: tuple[str, ...], num_rbf: int, rbf_max: float) -> None:
        super().__init__()
        self.encoder = PatchEncoder(patch_dim, point_dim, hidden, dim)
        self.blocks = tuple(blocks)
        self.layers = nn.ModuleList([AttentionLayer(dim, num_heads) for _ in blocks])
        self.bias = nn.ModuleList([DistanceBias(num_heads, num_rbf, rbf_max) if b == "self" else nn.Identity()
                                   for b in blocks])

    def forward(self, src_patch: torch.Tensor, src_point: torch.Tensor, src_xyz: torch.Tensor,
                ref_patch: torch.Tensor, ref_point: torch.Tensor, ref_xyz: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        fs = self.encoder(src_patch, src_point)                            # (N, d)
        fr = self.encoder(ref_patch, ref_point)                            # (M, d)
        for kind, layer, bias in zip(self.blocks, self.layers, self.bias):
            if kind == "self":
                fs = layer(fs, fs, bias=bias(src_xyz))
                fr = layer(fr, fr, bias=bias(ref_xyz))
            else:                                                          # sequential: ref sees updated src
                fs = layer(fs, fr)
                fr = layer(fr, fs)
        return fs, fr
