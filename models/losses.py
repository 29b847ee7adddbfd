"""Training losses: focal loss on Sinkhorn plans (official ``compute_correspondence_loss``, sinkhorn branch)."""
from __future__ import annotations

import torch


def focal_loss(plan: torch.Tensor, gt: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Mean focal loss over positives plus over negatives: plan, gt (N, M) -> scalar.

    As in the official code, alpha weighs the negatives too (not 1 - alpha).
    """
    p = plan.clamp(1e-6, 1 - 1e-6)
    pos = gt > 0.5
    loss_pos = -alpha * (1 - p[pos]) ** gamma * torch.log(p[pos])
    loss_neg = -alpha * p[~pos] ** gamma * torch.log(1 - p[~pos])
    lp = loss_pos.mean() if loss_pos.numel() else plan.sum() * 0.0
    return lp + loss_neg.mean()
