"""Differentiable-free geometry inside g_theta: weighted Procrustes without SVD, and rotary position encoding.

ONNX has no SVD/eig op, so the rotation comes from Horn's quaternion method: the rotation maximising the
weighted correlation is the top eigenvector of a symmetric 4x4 matrix, which we get by repeated squaring
(power iteration with 2^k steps). The result is always a proper rotation (det +1), so the SVD reflection fix
of the official code is not needed.
"""
from __future__ import annotations

import math

import torch


def horn_matrix(s: torch.Tensor) -> torch.Tensor:
    """Horn's symmetric 4x4 from the 3x3 correlation S_ab = sum w x_a y_b: (3, 3) -> (4, 4)."""
    sxx, sxy, sxz = s[0, 0], s[0, 1], s[0, 2]
    syx, syy, syz = s[1, 0], s[1, 1], s[1, 2]
    szx, szy, szz = s[2, 0], s[2, 1], s[2, 2]
    rows = [
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ]
    return torch.stack([torch.stack(r) for r in rows])


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) -> rotation (3, 3)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
    ])


def rotation_from_correlation(s: torch.Tensor, num_squarings: int = 12) -> torch.Tensor:
    """Rotation maximising tr(R^T S) for S = sum w (x - mu_x)(y - mu_y)^T (Horn): (3, 3) -> (3, 3)."""
    a = horn_matrix(s)
    a = a + a.abs().sum() * torch.eye(4, dtype=a.dtype) + 1e-12 * torch.eye(4, dtype=a.dtype)  # PSD shift
    for _ in range(num_squarings):                                         # a -> a^(2^k), normalised
        a = a @ a
        a = a / (a.abs().sum() + 1e-30)
    col = torch.argmax((a * torch.eye(4, dtype=a.dtype)).sum(1))               # argmax of the diagonal (no Diagonal op)
    q = a[:, col]
    q = q / (q.norm() + 1e-30)
    return quaternion_to_matrix(q)


def mutual_max_procrustes(conf: torch.Tensor, src: torch.Tensor, ref: torch.Tensor,
                          num_squarings: int = 12) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose from the plan's mutual maxima, weighted by their mass: conf (N, M) -> R (3, 3), t (3,).

    The official code takes the top K = max(N, M) entries of the flattened plan. Rows without a true match
    still have a (random) maximum, and least squares is not robust to them; an entry that is the maximum of
    both its row and its column is rarely noise. The weighted sums are matrix products over the masked plan,
    so there is no data-dependent TopK k and the graph stays shape-agnostic.
    """
    conf = conf.detach()
    row = conf.max(dim=1, keepdim=True).values                             # (N, 1)
    col = conf.max(dim=0, keepdim=True).values                             # (1, M)
    w = conf * ((conf >= row) & (conf >= col)).to(conf.dtype)              # (N, M), mutual maxima only
    total = w.sum() + 1e-8
    mu_s = (w.sum(1)[:, None] * src).sum(0) / total
    mu_r = (w.sum(0)[:, None] * ref).sum(0) / total
    s = (src - mu_s).transpose(0, 1) @ w @ (ref - mu_r) / total            # (3, 3) = sum w_ij x_i y_j^T
    r = rotation_from_correlation(s, num_squarings)
    return r, mu_r - r @ mu_s


def rope_cos_sin(pos: torch.Tensor, dim: int, voxel: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotary codes for 3-D positions: pos (N, 3) metres -> cos, sin (N, dim), dim divisible by 6."""
    nf = dim // 6
    freq = torch.exp(torch.arange(nf, dtype=pos.dtype) * (-2.0 * math.log(10000.0) / (dim // 3)))  # (nf,)
    ang = (pos / voxel)[:, :, None] * freq[None, None, :]                  # (N, 3, nf)
    ang = torch.stack([ang, ang], dim=-1).flatten(1)                       # (N, dim), pairs interleaved
    return torch.cos(ang), torch.sin(ang)


def apply_rope(f: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """RoPE(f; p) = f * cos + rot(f) * sin with rot(f)_{2i} = -f_{2i+1}, rot(f)_{2i+1} = f_{2i}: (N, d) -> (N, d)."""
    f2 = f.unflatten(-1, (-1, 2))
    rot = torch.stack([-f2[..., 1], f2[..., 0]], dim=-1).flatten(-2)
    return f * cos + rot * sin
