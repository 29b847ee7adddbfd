"""Torch forward diffusion q(E_t | E_0) with the paper's rigid noise, and a DDIM sampler for validation.

Notation (paper Sec. 3.2-3.4; same names as service/pipeline/ddim.py):
    x0 / E_0     ground-truth matching matrix (N, M), 1 at mutual-NN superpoint pairs
    x_t / E_t    noisy matrix at training timestep t: sqrt(alpha_bar_t) E_0 + sqrt(1 - alpha_bar_t) n
    n            rigid noise f_eps(e) = sign(e) * frac(|e|) * noise_scale, e ~ N(0, I)  (official 3DMatch)
    x0_pred      g_theta's prediction of E_0 (a Sinkhorn plan)
    eps_pred     (x_t - sqrt(a_t) x0_pred) / sqrt(1 - a_t)                     DDIM eq. (12)
    x_prev       sqrt(a_prev) x0_pred + sqrt(1 - a_prev - sigma^2) eps_pred + sigma z, sigma = eta * ...
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch


def rigid_noise(shape: tuple[int, ...], generator: torch.Generator | None, scale: float) -> torch.Tensor:
    """f_eps(e) = sign(e) * frac(|e|) * scale with e ~ N(0, 1): values in (-scale, scale)."""
    e = torch.randn(shape, generator=generator)
    return torch.sign(e) * torch.frac(e.abs()) * scale


def make_noise(kind: str, shape: tuple[int, ...], generator: torch.Generator | None, scale: float) -> torch.Tensor:
    """The forward-process noise n of the variant: "rigid" f_eps, or "deformable" plain N(0, 1)."""
    if kind == "deformable":
        return torch.randn(shape, generator=generator)
    return rigid_noise(shape, generator, scale)


def q_sample(x0: torch.Tensor, t: int, alpha_bar: np.ndarray, noise: torch.Tensor) -> torch.Tensor:
    """E_t = sqrt(a_t) E_0 + sqrt(1 - a_t) n: (N, M) -> (N, M)."""
    a = float(alpha_bar[t])
    return np.sqrt(a) * x0 + np.sqrt(1.0 - a) * noise


def ddim_step(alpha_bar: np.ndarray, t: int, t_prev: int, x_t: torch.Tensor, x0_pred: torch.Tensor,
              eta: float = 0.0, noise: torch.Tensor | None = None) -> torch.Tensor:
    """One DDIM update x_t -> x_{t_prev} from an x0 prediction (float64 schedule values)."""
    a_t, a_prev = float(alpha_bar[t]), float(alpha_bar[t_prev])
    eps = (x_t - np.sqrt(a_t) * x0_pred) / np.sqrt(1.0 - a_t)
    sigma = eta * np.sqrt((1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev))
    x = np.sqrt(a_prev) * x0_pred + np.sqrt(max(1.0 - a_prev - sigma ** 2, 0.0)) * eps
    if sigma > 0 and noise is not None:
        x = x + sigma * noise
    return x


def ddim_sample(step_fn: Callable[[torch.Tensor, int], torch.Tensor], shape: tuple[int, int],
                alpha_bar: np.ndarray, timesteps: np.ndarray, noise_scale: float, seed: int,
                eta: float = 0.0, noise: str = "rigid") -> tuple[torch.Tensor, torch.Tensor]:
    """Loop g_theta over ``timesteps`` (descending, S + 1 values): returns (final x, last x0_pred)."""
    g = torch.Generator().manual_seed(seed)
    x = make_noise(noise, shape, g, noise_scale)
    x0 = x
    for t, t_prev in zip(timesteps[:-1], timesteps[1:]):
        x0 = step_fn(x, int(t))
        x = ddim_step(alpha_bar, int(t), int(t_prev), x, x0, eta, make_noise(noise, shape, g, noise_scale) if eta else None)
    return x, x0
