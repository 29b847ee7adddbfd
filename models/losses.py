"""Training losses: focal loss on Sinkhorn plans (official ``compute_correspondence_loss``, sinkhorn branch)."""
from __future__ import annotations

import torch


def matching_nce(scores: torch.Tensor, matches: torch.Tensor) -> torch.Tensor:
    """Dual-softmax cross-entropy of the GT matches: scores (N, M), matches (P, 2) -> scalar.

    Our addition to the paper's losses: a direct descriptor signal. The focal loss on a 3-iteration Sinkhorn
    plan alone taught the backbone almost nothing in a CPU-sized budget (coarse inlier ratio ~2 % after
    3000 steps); cross-entropy over each matched row and column is the SuperGlue / LoFTR-style remedy.
    """
    if len(matches) == 0:
        return scores.sum() * 0.0
    i, j = matches[:, 0], matches[:, 1]
    row = torch.log_softmax(scores[i], dim=1).gather(1, j[:, None])           # (P, 1)
    col = torch.log_softmax(scores[:, j].transpose(0, 1), dim=1).gather(1, i[:, None])
    return -(row.mean() + col.mean()) / 2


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
