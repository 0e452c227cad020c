"""BEV detection head on the volume, CenterPoint-style (anchor-free): the volume's Z layers are folded
into channels, a small 2D conv trunk, then a per-class heatmap and a per-cell regression
(``detection.targets.REG_FIELDS``).

Why this head and not the paper's (UVTR's DETR-style query head): a dense head trains in minutes on a
CPU, needs no Hungarian matching, and decodes by max-pool + top-K without NMS. A query-based head
fits behind the same interface: ``forward(volume) -> dict`` of raw outputs, ``losses(outputs,
targets)``, ``decode(outputs) -> list of per-sample box dicts`` (see ``visionpad.detection.decode``).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from visionpad.detection.classes import DETECTION_CLASSES
from visionpad.detection.decode import decode
from visionpad.detection.targets import REG_FIELDS
from visionpad.detection.loss import detection_losses

HEATMAP_PRIOR = 0.1  # initial heatmap probability (bias -log((1 - p) / p) = -2.19, CenterNet / CenterPoint)


def _conv_bn_relu(cin, cout):
    return [nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class CenterHead(nn.Module):
    def __init__(self, channels: int, grid_z: int, hidden: int, grid_min, grid_max, grid_dims, top_k: int = 100,
                 w_heatmap: float = 1.0, w_reg: float = 0.25):
        super().__init__()
        self.grid = (tuple(grid_min), tuple(grid_max), tuple(grid_dims))
        self.top_k, self.w_heatmap, self.w_reg = top_k, w_heatmap, w_reg
        self.trunk = nn.Sequential(*_conv_bn_relu(channels * grid_z, hidden), *_conv_bn_relu(hidden, hidden))
        self.heatmap = nn.Sequential(*_conv_bn_relu(hidden, hidden), nn.Conv2d(hidden, len(DETECTION_CLASSES), 1))
        self.reg = nn.Sequential(*_conv_bn_relu(hidden, hidden), nn.Conv2d(hidden, len(REG_FIELDS), 1))
        nn.init.constant_(self.heatmap[-1].bias, -math.log((1 - HEATMAP_PRIOR) / HEATMAP_PRIOR))

    def forward(self, volume: torch.Tensor) -> dict:  # [B, C, X, Y, Z] -> heatmap [B, n_cls, X, Y], reg [B, 10, X, Y]
        bev = volume.permute(0, 1, 4, 2, 3).flatten(1, 2)  # [B, C*Z, X, Y]
        f = self.trunk(bev)
        return {"heatmap": self.heatmap(f), "reg": self.reg(f)}

    def losses(self, outputs: dict, targets: dict) -> dict:
        return detection_losses(outputs, targets, self.w_heatmap, self.w_reg)

    def decode(self, outputs: dict) -> list[dict]:
        return decode(outputs["heatmap"], outputs["reg"], *self.grid, top_k=self.top_k)
