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

    def __init__(self, dim: int, num_heads: int, rel_dim: int = 0) -> None:
        super().__init__()
        self.h, self.dh = num_heads, dim // num_heads
        self.rel = nn.Linear(rel_dim, dim, bias=False) if rel_dim else None
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.o = nn.Linear(dim, dim, bias=False)
        self.norm1 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(2 * dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, s: torch.Tensor, rope_x: tuple[torch.Tensor, torch.Tensor] | None = None,
                rope_s: tuple[torch.Tensor, torch.Tensor] | None = None,
                rel: torch.Tensor | None = None) -> torch.Tensor:
        """rel (N, M, rel_dim): a pairwise geometric embedding; adds q_i . W_r rel_ij to the logits
        (GeoTransformer's geometric self-attention)."""
        q, k, v = self.q(x), self.k(s), self.v(s)                          # (N, d), (M, d), (M, d)
        if rope_x is not None and rope_s is not None:
            q, k = apply_rope(q, *rope_x), apply_rope(k, *rope_s)
        q = q.unflatten(-1, (self.h, self.dh)).transpose(0, 1)             # (h, N, dh)
        k = k.unflatten(-1, (self.h, self.dh)).transpose(0, 1)             # (h, M, dh)
        v = v.unflatten(-1, (self.h, self.dh)).transpose(0, 1)             # (h, M, dh)
        logits = q @ k.transpose(1, 2)                                     # (h, N, M)
        if rel is not None and self.rel is not None:
            # q_i . (W_r rel_ij) = (W_r^T q_i) . rel_ij: project the queries, never build an (N, M, d) tensor
            w = self.rel.weight.unflatten(0, (self.h, self.dh))            # (h, dh, rel_dim)
            q_rel = torch.matmul(q, w).transpose(0, 1)                     # (N, h, rel_dim)
            logits = logits + torch.matmul(q_rel, rel.transpose(1, 2)).transpose(0, 1)  # (h, N, M)
        logits = logits / math.sqrt(self.dh)
        msg = (logits.softmax(dim=-1) @ v).transpose(0, 1).flatten(1)      # (N, d)
        msg = self.norm1(self.o(msg))
        msg = self.norm2(self.mlp(torch.cat([x, msg], dim=1)))
        return x + msg


class GeometricEmbedding(nn.Module):
    """Rotation- and normal-sign-invariant pairwise embedding of superpoints (a point-pair feature):
    pos (N, 3), normals (N, 3) -> (N, N, dim).

    Sinusoids of the distance |p_j - p_i| / sigma, plus |n_i . d_ij|, |n_j . d_ij|, |n_i . n_j| with d_ij the unit
    offset, then a 2-layer MLP. GeoTransformer embeds distances and triplet angles; we use the superpoint normals'
    angles instead, which are cheaper and need no neighbour search. ``signed`` (oriented normals): the cosines
    keep their sign and the triple product n_i . (n_j x d_ij) is added, so the embedding tells a configuration
    from its mirror image.
    """

    def __init__(self, dim: int, num_freqs: int = 8, sigma: float = 0.2, signed: bool = False) -> None:
        super().__init__()
        self.register_buffer("freqs", torch.exp(torch.arange(num_freqs, dtype=torch.float32) * (-math.log(100.0) / num_freqs)))
        self.sigma, self.signed = sigma, signed
        self.mlp = nn.Sequential(nn.Linear(2 * num_freqs + 3 + int(signed), dim), nn.ReLU(), nn.Linear(dim, dim))

    def forward(self, pos: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        off = pos[None, :, :] - pos[:, None, :]                             # (N, N, 3) p_j - p_i
        dist = (off * off).sum(-1).clamp_min(1e-12).sqrt()                 # (N, N)
        d_hat = off / (dist[..., None] + 1e-6)
        a_i = (d_hat * normals[:, None, :]).sum(-1)
        a_j = (d_hat * normals[None, :, :]).sum(-1)
        a_n = normals @ normals.transpose(0, 1)
        ang = (dist / self.sigma)[..., None] * self.freqs                   # (N, N, F)
        parts = [torch.sin(ang), torch.cos(ang)]
        if self.signed:
            # oriented normals: signed cosines and det[n_i, n_j, d_ij], which flips under a reflection
            n_j = normals[None, :, :].expand_as(d_hat)
            cross = n_j[..., [1, 2, 0]] * d_hat[..., [2, 0, 1]] - n_j[..., [2, 0, 1]] * d_hat[..., [1, 2, 0]]
            triple = (normals[:, None, :] * cross).sum(-1)                 # n_i . (n_j x d_ij)
            parts += [a_i[..., None], a_j[..., None], a_n[..., None], triple[..., None]]
        else:
            parts += [a_i.abs()[..., None], a_j.abs()[..., None], a_n.abs()[..., None]]
        return self.mlp(torch.cat(parts, dim=-1))
