"""Per-voxel velocity (m/s, x and y of the current ego frame): Conv3d-BN-ReLU refinement and a
2-layer MLP whose last layer starts at zero (no motion until the warp loss says otherwise)."""

from __future__ import annotations

import torch
import torch.nn as nn


class VelocityHead(nn.Module):
    def __init__(self, channels, hidden):
        super().__init__()
        self.refine = nn.Sequential(nn.Conv3d(channels, hidden, 3, padding=1, bias=False), nn.BatchNorm3d(hidden),
                                    nn.ReLU(inplace=True))
        self.mlp = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 2))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:  # [B, C, X, Y, Z] -> [B, 2, X, Y, Z]
        h = self.refine(volume)
        return self.mlp(h.permute(0, 2, 3, 4, 1)).permute(0, 4, 1, 2, 3)
