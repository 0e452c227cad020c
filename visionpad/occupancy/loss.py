"""Occupancy losses: class-weighted cross-entropy over the trained voxels, and an optional Lovász-softmax
term (Berman et al., CVPR 2018), a convex surrogate of 1 - IoU per class that targets the mIoU directly.

Lovász-softmax is hand-written: no maintained library among this project's dependencies provides it
(it lives in research repositories only).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

ENET_C = 1.02  # ENet's class weighting w_c = 1 / ln(c + p_c): weights lie in (1 / ln(2.02), 1 / ln(1.02)] = (1.42, 50.5]


def enet_class_weights(counts) -> np.ndarray:
    """[18] float32 weights from voxel counts per class (ENet, Paszke et al. 2016); absent classes get the
    largest weight (it multiplies no voxel)."""
    counts = np.asarray(counts, np.float64)
    p = counts / max(counts.sum(), 1.0)
    return (1.0 / np.log(ENET_C + p)).astype(np.float32)


def lovasz_grad(gt_sorted: torch.Tensor) -> torch.Tensor:  # [P] 0/1 in order of decreasing error
    """Gradient of the Lovász extension of the Jaccard loss at the sorted errors (Berman et al., Alg. 1)."""
    gts = gt_sorted.sum()
    inter = gts - gt_sorted.cumsum(0)
    union = gts + (1 - gt_sorted).cumsum(0)
    jac = 1.0 - inter / union
    jac[1:] = jac[1:] - jac[:-1]
    return jac


def lovasz_softmax(probs: torch.Tensor,   # [P, C] class probabilities
                   labels: torch.Tensor) -> torch.Tensor:  # [P] long
    """Mean over the classes present in ``labels`` of the Lovász extension of 1 - IoU_c."""
    losses = []
    for c in torch.unique(labels).tolist():
        fg = (labels == c).to(probs.dtype)
        err = (fg - probs[:, c]).abs()
        err_sorted, perm = torch.sort(err, descending=True)
        losses.append(torch.dot(err_sorted, lovasz_grad(fg[perm])))
    return torch.stack(losses).mean() if losses else probs.sum() * 0.0


def occupancy_losses(logits: torch.Tensor,   # [P, 18]
                     labels: torch.Tensor,   # [P] long
                     class_weights: torch.Tensor | None, w_ce: float, w_lovasz: float) -> dict:
    logits = logits.float()
    ce = F.cross_entropy(logits, labels, weight=class_weights)
    out = {"ce": ce, "total": w_ce * ce}
    if w_lovasz > 0:
        lz = lovasz_softmax(logits.softmax(-1), labels)
        out["lovasz"] = lz
        out["total"] = out["total"] + w_lovasz * lz
    return out
