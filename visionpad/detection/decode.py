"""Peak decoding of the BEV head (CenterPoint): 3x3 max-pool keeps local maxima, top-K over every
class and cell, then each peak's regression gives its box. No NMS: a peak is one box."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from visionpad.detection.targets import bev_cell

# decoded sizes are clamped to [5 cm, 25 m] (beyond every nuScenes class; a trailer is ~12 m): an untrained
# head's log-size can be anything, and exp() of it would overflow into boxes the size of the map
LOG_SIZE_MIN, LOG_SIZE_MAX = math.log(0.05), math.log(25.0)


def decode(heatmap_logits: torch.Tensor,  # [B, n_cls, X, Y]
           reg: torch.Tensor,             # [B, 10, X, Y] (targets.REG_FIELDS)
           grid_min, grid_max, grid_dims, top_k: int = 100, pool: int = 3) -> list[dict]:
    """Per batch element a dict of ``score [K]``, ``label [K]`` (class index), ``center [K,3]``,
    ``size_wlh [K,3]``, ``yaw [K]``, ``velocity [K,2]`` in the reference ego frame, best score first."""
    B, C, X, Y = heatmap_logits.shape
    sx, sy = bev_cell(grid_min, grid_max, grid_dims)
    heat = heatmap_logits.float().sigmoid()
    peaks = heat * (F.max_pool2d(heat, pool, 1, pool // 2) == heat)
    k = min(top_k, C * X * Y)
    score, idx = peaks.flatten(1).topk(k, dim=1)                      # [B, K]
    label, cell = idx // (X * Y), idx % (X * Y)
    i, j = cell // Y, cell % Y
    r = reg.float().flatten(2).gather(2, cell[:, None].expand(-1, reg.shape[1], -1))  # [B, 10, K]
    out = []
    for b in range(B):
        rb = r[b]
        x = grid_min[0] + (i[b].float() + rb[0]) * sx
        y = grid_min[1] + (j[b].float() + rb[1]) * sy
        keep = score[b] > 0  # a suppressed (non-maximum) cell scores exactly 0
        out.append({"score": score[b][keep], "label": label[b][keep],
                    "center": torch.stack([x, y, rb[2]], -1)[keep],
                    "size_wlh": rb[3:6].T.clamp(LOG_SIZE_MIN, LOG_SIZE_MAX).exp()[keep],
                    "yaw": torch.atan2(rb[6], rb[7])[keep],
                    "velocity": rb[8:10].T[keep]})
    return out
