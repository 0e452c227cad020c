"""Per-voxel semantic occupancy head on the volume, read out at the Occ3D grid's voxel centres.

The volume lives in the reference ego frame at the model's grid (cpu-tiny: 1 m x 1 m x 2 m cells); the
labels live on Occ3D's 0.4 m grid in the LIDAR_TOP key frame's ego frame. The head refines the volume
with one 3D convolution, samples those features trilinearly at every Occ3D voxel centre (mapped into the
reference frame by ``T_ref_occ``), and classifies each sample with a small MLP. Features are resampled
rather than logits so that the classifier sees each Occ3D voxel's own interpolated context, and the
centre's height inputs (its z over the grid, and its offset from the nearest model layer in layer
units) let one coarse layer split into the several 0.4 m layers it covers (road surface vs. the air
above it). A voxel whose centre lies outside the model's grid has no features: it is not trained, and
it is predicted free.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from visionpad.geometry.voxels import metric_to_grid_sample
from visionpad.occupancy.classes import NUM_CLASSES

HEIGHT_INPUTS = 2  # z normalised over the grid, offset from the nearest model layer centre (layer units)


class OccupancyHead(nn.Module):
    def __init__(self, channels: int, hidden: int, grid_min, grid_max, grid_dims):
        super().__init__()
        self.grid_min, self.grid_max, self.grid_dims = tuple(grid_min), tuple(grid_max), tuple(grid_dims)
        self.refine = nn.Sequential(nn.Conv3d(channels, hidden, 3, padding=1, bias=False), nn.BatchNorm3d(hidden),
                                    nn.ReLU(inplace=True))
        self.classify = nn.Sequential(nn.Linear(hidden + HEIGHT_INPUTS, hidden), nn.ReLU(inplace=True),
                                      nn.Linear(hidden, NUM_CLASSES))

    def inside(self, points: torch.Tensor) -> torch.Tensor:  # [..., 3] reference frame -> [...] bool
        lo = torch.as_tensor(self.grid_min, dtype=points.dtype, device=points.device)
        hi = torch.as_tensor(self.grid_max, dtype=points.dtype, device=points.device)
        return ((points >= lo) & (points < hi)).all(-1)

    def features(self, volume: torch.Tensor) -> torch.Tensor:  # [B, C, X, Y, Z] -> [B, hidden, X, Y, Z]
        return self.refine(volume)

    def classify_points(self, feats: torch.Tensor,    # [B, hidden, X, Y, Z] from features()
                        points: torch.Tensor) -> torch.Tensor:  # [B, P, 3] reference frame -> logits [B, P, 18]
        B, P, _ = points.shape
        g = metric_to_grid_sample(points, self.grid_min, self.grid_max).reshape(B, 1, 1, P, 3)
        f = F.grid_sample(feats, g.to(feats.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
        f = f.reshape(B, -1, P).transpose(1, 2)                                   # [B, P, hidden]
        z0, z1, nz = self.grid_min[2], self.grid_max[2], self.grid_dims[2]
        z = points[..., 2:3]
        layer = (z - z0) / ((z1 - z0) / nz) - 0.5                                 # layer index, continuous
        h = torch.cat([2 * (z - z0) / (z1 - z0) - 1, layer - layer.round()], -1).to(f.dtype)
        return self.classify(torch.cat([f, h], -1))
