"""Log-domain Sinkhorn with a learnable dustbin (SuperGlue / Lepard / Diff-Reg ``log_optimal_transport``).

ONNX note: the marginals use counts derived with tensor ops (``ones_like(...).sum()``), not Python ints, so
the exported graph stays correct at every (N, M) (see shared/notes/onnx-export-facts.md: shape-derived Python
scalars are baked in silently).
"""
from __future__ import annotations

import torch


def logsumexp(x: torch.Tensor, dim: int) -> torch.Tensor:
    """torch.logsumexp, but exported as ReduceMax/Exp/ReduceSum/Log: onnxruntime's ReduceLogSumExp kernel
    took 27 % of a 512 x 512 denoiser call on 2 cores (profiled); the decomposed form is several times faster.
    The shift is detached: lse(x) = m + log sum exp(x - m) holds for any m, and so does its gradient."""
    if not torch.onnx.is_in_onnx_export():
        return torch.logsumexp(x, dim=dim)
    m = x.amax(dim=dim, keepdim=True).detach()
    return (m + torch.log(torch.exp(x - m).sum(dim=dim, keepdim=True))).squeeze(dim)


def log_sinkhorn(scores: torch.Tensor, alpha: torch.Tensor, num_iterations: int) -> torch.Tensor:
    """Log transport plan with dustbins: scores (N, M), alpha scalar -> (N + 1, M + 1).

    Rows have mass 1/(N+M) each and the dustbin row M/(N+M) (columns likewise); the returned log-plan is
    rescaled by +log(N+M) so a fully matched row sums to 1.
    """
    ones_n = torch.ones_like(scores[:, 0])                                 # (N,)
    ones_m = torch.ones_like(scores[0, :])                                 # (M,)
    n, m = ones_n.sum(), ones_m.sum()
    a = alpha.reshape(1, 1)
    z = torch.cat([torch.cat([scores, a * ones_n[:, None]], 1),
                   torch.cat([a * ones_m[None, :], a], 1)], 0)             # (N+1, M+1)
    norm = -torch.log(n + m)
    log_mu = torch.cat([norm * ones_n, (torch.log(m) + norm).reshape(1)])  # (N+1,)
    log_nu = torch.cat([norm * ones_m, (torch.log(n) + norm).reshape(1)])  # (M+1,)
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(num_iterations):
        u = log_mu - logsumexp(z + v[None, :], dim=1)
        v = log_nu - logsumexp(z + u[:, None], dim=0)
    return z + u[:, None] + v[None, :] - norm


def sinkhorn_plan(scores: torch.Tensor, alpha: torch.Tensor, num_iterations: int) -> torch.Tensor:
    """Plan without dustbins, values in [0, 1]: (N, M) -> (N, M)."""
    return log_sinkhorn(scores, alpha, num_iterations)[:-1, :-1].exp()
