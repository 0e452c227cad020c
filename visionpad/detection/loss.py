"""Detection losses of the BEV head: Gaussian focal loss on the heatmaps (CenterNet) and weighted L1 on
the regression at the positives' cells (CenterPoint), each normalised by the number of positives."""

from __future__ import annotations

import torch

FOCAL_ALPHA, FOCAL_BETA = 2.0, 4.0  # CenterNet's exponents (easy-example and near-peak down-weighting)
PROB_EPS = 1e-4                      # probabilities clamped to [eps, 1 - eps] so the logs stay finite
# per-field weights of the regression L1 (targets.REG_FIELDS): CenterPoint's nuScenes code_weights,
# velocity at 0.2
REG_FIELD_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)


def gaussian_focal_loss(logits: torch.Tensor,   # [B, n_cls, X, Y]
                        target: torch.Tensor) -> torch.Tensor:  # [B, n_cls, X, Y] Gaussian splats, peaks = 1
    """Sum over cells of the penalty-reduced focal loss, divided by max(1, number of peaks)."""
    p = logits.float().sigmoid().clamp(PROB_EPS, 1 - PROB_EPS)
    pos = target.eq(1).float()
    neg_w = (1 - target).pow(FOCAL_BETA) * (1 - pos)
    pos_loss = -(torch.log(p) * (1 - p).pow(FOCAL_ALPHA) * pos).sum()
    neg_loss = -(torch.log(1 - p) * p.pow(FOCAL_ALPHA) * neg_w).sum()
    return (pos_loss + neg_loss) / pos.sum().clamp_min(1.0)


def regression_l1(pred: torch.Tensor,    # [B, 10, X, Y]
                  target: torch.Tensor,  # [B, 10, X, Y]
                  weight: torch.Tensor) -> torch.Tensor:  # [B, 10, X, Y], 1 at positives (velocity 0 when unknown)
    w = weight * torch.tensor(REG_FIELD_WEIGHTS, device=pred.device, dtype=torch.float32)[None, :, None, None]
    n_pos = weight[:, 0].sum().clamp_min(1.0)
    return ((pred.float() - target).abs() * w).sum() / n_pos


def detection_losses(out: dict, targets: dict, w_heatmap: float, w_reg: float) -> dict:
    """``out``: head outputs (``heatmap``, ``reg``); ``targets``: batched ``heatmap``, ``reg``,
    ``reg_weight``. Returns total, heatmap, reg (scalars)."""
    hm = gaussian_focal_loss(out["heatmap"], targets["heatmap"])
    rg = regression_l1(out["reg"], targets["reg"], targets["reg_weight"])
    return {"total": w_heatmap * hm + w_reg * rg, "heatmap": hm, "reg": rg}
