"""Backbone: rotation-invariant patch features -> superpoint features, with geometric self- and cross-attention.

Runs once per pair. Inputs come from ``service.pipeline.preprocess.prepare_cloud`` (the same NumPy code in
training and serving). Everything the backbone sees is invariant to rotations of either cloud, so its
features are too: the source may arrive in any frame.
"""
from __future__ import annotations

import torch
from torch import nn

from models.layers import AttentionLayer, GeometricEmbedding


class PointBatchNorm(nn.BatchNorm1d):
    """BatchNorm over every leading axis (points, neighbours): (..., C) -> (..., C). Eval mode (export) uses
    the running statistics, so a point's feature never depends on the other points of its cloud."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training:
            return super().forward(x.reshape(-1, x.shape[-1])).reshape(x.shape)
        # eval / export: a broadcast affine map, so no traced shape is baked into the graph
        scale = self.weight / torch.sqrt(self.running_var + self.eps)
        return (x - self.running_mean) * scale + self.bias


class PatchEncoder(nn.Module):
    """PointNet over each superpoint's neighbourhood: patch (N, k, Fp), point (N, Fs) -> (N, d)."""

    def __init__(self, patch_dim: int, point_dim: int, hidden: int, dim: int) -> None:
        super().__init__()
        # BatchNorm after each Linear (PointNet): the raw invariant features vary little between points
        # (std 0.02-0.1), and without it the encoder output was nearly the same for every point at init, so
        # the matching scores were flat and the descriptors did not train (NCE stuck at log N).
        self.local = nn.Sequential(nn.Linear(patch_dim, hidden), PointBatchNorm(hidden), nn.ReLU(),
                                   nn.Linear(hidden, 2 * hidden), PointBatchNorm(2 * hidden), nn.ReLU(),
                                   nn.Linear(2 * hidden, 2 * hidden))
        self.head = nn.Sequential(nn.Linear(4 * hidden + point_dim, dim), PointBatchNorm(dim), nn.ReLU(),
                                  nn.Linear(dim, dim))

    def forward(self, patch: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
        h = self.local(patch)                                              # (N, k, 2h)
        pooled = torch.cat([h.max(dim=1).values, h.mean(dim=1), point], dim=1)  # (N, 4h + Fs)
        return self.head(pooled)


class Backbone(nn.Module):
    """(src patch, point feats, xyz, normals, ref ...) -> src_feats (N, d), ref_feats (M, d)."""

    def __init__(self, patch_dim: int, point_dim: int, hidden: int, dim: int, num_heads: int,
                 blocks: tuple[str, ...], rel_dim: int, rel_freqs: int, rel_sigma: float,
                 rel_signed: bool = False) -> None:
        super().__init__()
        self.encoder = PatchEncoder(patch_dim, point_dim, hidden, dim)
        self.geo = GeometricEmbedding(rel_dim, rel_freqs, rel_sigma, rel_signed)
        self.blocks = tuple(blocks)
        self.layers = nn.ModuleList([AttentionLayer(dim, num_heads, rel_dim if b == "self" else 0) for b in blocks])

    def forward(self, src_patch: torch.Tensor, src_point: torch.Tensor, src_xyz: torch.Tensor, src_normals: torch.Tensor,
                ref_patch: torch.Tensor, ref_point: torch.Tensor, ref_xyz: torch.Tensor, ref_normals: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        fs = self.encoder(src_patch, src_point)                            # (N, d)
        fr = self.encoder(ref_patch, ref_point)                            # (M, d)
        geo_s = self.geo(src_xyz, src_normals)                             # (N, N, rel_dim), shared by the layers
        geo_r = self.geo(ref_xyz, ref_normals)                             # (M, M, rel_dim)
        for kind, layer in zip(self.blocks, self.layers):
            if kind == "self":
                fs = layer(fs, fs, rel=geo_s)
                fr = layer(fr, fr, rel=geo_r)
            else:                                                          # sequential: ref sees updated src
                fs = layer(fs, fr)
                fr = layer(fr, fs)
        return fs, fr
