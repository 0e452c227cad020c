"""Map segmentation loss: a sigmoid focal loss per channel (BEVFusion's ``sigmoid_focal_loss``, gamma 2, no alpha),
the mean over the canvas cells inside the model's grid, summed over the channels.

Why per-channel sigmoids: the map layers overlap (a zebra and a divider lie on the drivable area), so a cell has
several labels. Why focal: thin classes (dividers, stop lines, crossing edges) cover well under 1 % of the cells;
the focal term (1 - p_t)^gamma stops the many easy background cells from dominating, as in BEVFusion. Cells outside
the grid carry no features and are left out.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def sigmoid_focal(logits: torch.Tensor,   # [B, K, X, Y]
                  target: torch.Tensor,   # [B, K, X, Y] {0, 1}
                  gamma: float) -> torch.Tensor:  # -> [B, K, X, Y] per-cell loss
    x, t = logits.float(), target.float()
    ce = F.binary_cross_entropy_with_logits(x, t, reduction="none")
    p = torch.sigmoid(x)
    p_t = p * t + (1 - p) * (1 - t)
    return ce * (1 - p_t) ** gamma if gamma else ce


def map_losses(logits: torch.Tensor,    # [B, K, X, Y]
               target: torch.Tensor,    # [B, K, X, Y]
               valid: torch.Tensor,     # [B, X, Y] bool: cells trained
               gamma: float, weight: float) -> dict:
    """{"total", "focal"}: per channel, the mean focal loss over the valid cells; summed over channels."""
    v = valid[:, None].float()
    per_channel = (sigmoid_focal(logits, target, gamma) * v).sum((0, 2, 3)) / v.sum((0, 2, 3)).clamp_min(1.0)
    focal = per_channel.sum()
    return {"total": weight * focal, "focal": focal}
