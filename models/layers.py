"""Attention written with explicit Linear + matmul + softmax (nn.MultiheadAttention with N != M exports
broken: shared/notes/onnx-export-facts.md). Each layer: multi-head attention, LayerNorm'd message, a 2-layer
MLP on [x; message] (Lepard / Diff-Reg ``GeometryAttentionLayer``), residual.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from models.geometry import apply_rope


class AttentionLayer(nn.Module):
    """x (N, d) attends to s (M, d) -> (N, d). Optional rotary codes for queries/keys, optional logit bias."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.h, self.dh = num_heads, dim // num_heads
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.o = nn.Linear(dim, dim, bias=False)
        self.norm1 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(2 * dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, s: torch.Tensor, rope_x: tuple[torch.Tensor, torch.Tensor] | None = None,
                rope_s: tuple[torch.Tensor, torch.Tensor] | None = None,
                bias: torch.Tensor | None = None) -> torch.Tensor:
        q, k, v = self.q(x), self.k(s), self.v(s)                          # (N, d), (M, d), (M, d)
        if rope_x is not None and rope_s is not None:
            q, k = apply_rope(q, *rope_x), apply_rope(k, *rope_s)
        q = q.unflatten(-1, (self.h, self.dh)).transpose(0, 1)             # (h, N, dh)
        k = k.unflatten(-1, (self.h, self.dh)).transpose(0, 1)             # (h, M, dh)
        v = v.unflatten(-1, (self.h, self.dh)).transpose(0, 1)             # (h, M, dh)
        logits = q @ k.transpose(1, 2) / math.sqrt(self.dh)                # (h, N, M)
        if bias is not None:
            logits = logits + bias
        msg = (logits.softmax(dim=-1) @ v).transpose(0, 1).flatten(1)      # (N, d)
        msg = self.norm1(self.o(msg))
        msg = self.norm2(self.mlp(torch.cat([x, msg], dim=1)))
        return x + msg


class DistanceBias(nn.Module):
    """Rotation-invariant geometric embedding for self-attention: pairwise distances -> per-head logit bias.

    pos (N, 3) -> (h, N, N). Gaussian RBFs of |p_i - p_j| then a linear map to heads (GeoTransformer's
    geometric structure embedding, distance part only).
    """

    def __init__(self, num_heads: int, num_rbf: int, rbf_max: float) -> None:
        super().__init__()
        self.register_buffer("centers", torch.linspace(0.0, rbf_max, num_rbf), persistent=True)
        self.gamma = (num_rbf / rbf_max) ** 2
        self.proj = nn.Linear(num_rbf, num_heads)

    def forward(self, pos: torch.Tensor) -> torch.Tensor:
        d = torch.cdist(pos, pos) if not torch.onnx.is_in_onnx_export() else \
            ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1).clamp_min(0).sqrt()
        rbf = torch.exp(-self.gamma * (d[..., None] - self.centers) ** 2)   # (N, N, B)
        return self.proj(rbf).permute(2, 0, 1)                              # (h, N, N)
