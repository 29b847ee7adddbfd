"""Diffusion schedule in NumPy (float64): the only copy of these formulas.

Export writes ``alpha_bar`` and ``timesteps`` from here into ``manifest.json``; the service reads the arrays
and never recomputes the betas. Notation (paper Sec. 3, official code):
    beta_t       forward noise variance at step t            (cosine schedule, Nichol & Dhariwal, s = 0.008)
    alpha_bar_t  prod_{s<=t} (1 - beta_s)                     eq. q(E_t | E_0) = N(sqrt(alpha_bar_t) E_0, ...)
    timesteps    the S + 1 training-timestep values visited by DDIM, descending, last one 0
"""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def alpha_bar_schedule(num_train_timesteps: int = 1000, schedule: str = "cosine", cosine_s: float = 0.008,
                       beta_start: float = 1e-4, beta_end: float = 2e-2) -> NDArray[np.float64]:
    """alpha_bar_t for t = 0 .. T-1: (T,) float64, strictly decreasing."""
    T = num_train_timesteps
    if schedule == "cosine":
        x = np.linspace(0, T, T + 1, dtype=np.float64)
        ac = np.cos(((x / T) + cosine_s) / (1 + cosine_s) * np.pi * 0.5) ** 2
        ac = ac / ac[0]
        betas = np.clip(1.0 - ac[1:] / ac[:-1], 0.0, 0.999)
    elif schedule == "linear":
        betas = np.linspace(beta_start, beta_end, T, dtype=np.float64)
    else:
        raise ValueError(f"unknown beta schedule {schedule!r}")
    return np.cumprod(1.0 - betas)


def inference_timesteps(num_inference_steps: int, num_train_timesteps: int = 1000) -> NDArray[np.int64]:
    """DDIM visiting order: int(linspace(0, T-1, S+1)) reversed -> (S+1,) int64, descending, ends at 0."""
    if num_inference_steps < 1:
        raise ValueError("num_inference_steps must be >= 1")
    t = np.linspace(0, num_train_timesteps - 1, num_inference_steps + 1).astype(np.int64)
    return t[::-1].copy()
