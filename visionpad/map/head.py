"""BEV map segmentation head on the volume (BEVFusion's ``BEVSegmentationHead`` design on our volume).

The volume's height layers are stacked into channels (``[B, C*Z, X, Y]``, the BEV feature) and reduced by a 1x1
convolution; the features are resampled bilinearly at the centres of the canvas cells that lie inside the model's
grid (BEVFusion's ``BEVGridTransform``: the canvas need not have the grid's cells), and classified there by two 3x3
convolutions and a 1x1 one, one logit per map channel (``map.classes.MAP_CLASSES``, each its own sigmoid: the layers
overlap). A cell outside the grid has no features: it gets ``OUTSIDE_LOGIT`` (predicted absent) and is not trained.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from visionpad.map.canvas import Canvas
from visionpad.map.classes import NUM_MAP_CLASSES

OUTSIDE_LOGIT = -20.0  # sigmoid(-20) = 2e-9: below every evaluation threshold


class MapHead(nn.Module):
    def __init__(self, channels: int, depth: int, hidden: int, grid_min, grid_max, canvas: Canvas,
                 classes: int = NUM_MAP_CLASSES):
        super().__init__()
        self.canvas, self.classes = canvas, classes
        self.reduce = nn.Sequential(nn.Conv2d(channels * depth, hidden, 1, bias=False), nn.BatchNorm2d(hidden),
                                    nn.ReLU(inplace=True))
        self.classifier = nn.Sequential(
            nn.Conv2d(hidden, hidden, 3, padding=1, bias=False), nn.BatchNorm2d(hidden), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1, bias=False), nn.BatchNorm2d(hidden), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, classes, 1))
        inside = canvas.inside(grid_min, grid_max)
        ii, jj = np.nonzero(inside.any(1))[0], np.nonzero(inside.any(0))[0]
        if not len(ii):
            raise ValueError(f"the map canvas {canvas} has no cell inside the model's grid {grid_min}..{grid_max}")
        self.crop = (int(ii[0]), int(ii[-1]) + 1, int(jj[0]), int(jj[-1]) + 1)
        c = canvas.centres()[self.crop[0]:self.crop[1], self.crop[2]:self.crop[3]]       # [Xc, Yc, 2]
        # grid_sample on [B, C, X, Y]: grid[..., 0] runs along Y (width), grid[..., 1] along X (height)
        gx = 2 * (c[..., 0] - grid_min[0]) / (grid_max[0] - grid_min[0]) - 1
        gy = 2 * (c[..., 1] - grid_min[1]) / (grid_max[1] - grid_min[1]) - 1
        self.register_buffer("sample_grid", torch.from_numpy(np.stack([gy, gx], -1)[None].astype(np.float32)),
                             persistent=False)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:  # [B, C, X, Y, Z] -> logits [B, K, Xc, Yc] (canvas)
        B, C, X, Y, Z = volume.shape
        bev = volume.permute(0, 1, 4, 2, 3).reshape(B, C * Z, X, Y)
        f = self.reduce(bev)
        f = F.grid_sample(f, self.sample_grid.expand(B, -1, -1, -1).to(f.dtype), mode="bilinear",
                          padding_mode="zeros", align_corners=False)
        logits = self.classifier(f)
        out = logits.new_full((B, self.classes, *self.canvas.dims), OUTSIDE_LOGIT)
        i0, i1, j0, j1 = self.crop
        out[:, :, i0:i1, j0:j1] = logits
        return out
