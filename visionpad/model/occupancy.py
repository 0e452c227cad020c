"""The downstream occupancy model: the pre-training encoder (same parameter names) + a per-voxel head."""

from __future__ import annotations

import torch

from visionpad.config import Config
from visionpad.model.encoder import VolumeEncoder
from visionpad.model.occupancy_head import OccupancyHead


def occ_points_in_ref(T_ref_occ: torch.Tensor,   # [B, 4, 4]
                      centres: torch.Tensor) -> torch.Tensor:  # [P, 3] Occ3D-grid frame -> [B, P, 3] reference frame
    T = T_ref_occ.to(centres.dtype)
    return torch.einsum("bij,pj->bpi", T[:, :3, :3], centres) + T[:, None, :3, 3]


class OccupancyModel(VolumeEncoder):
    def __init__(self, cfg: Config):
        super().__init__(cfg)  # the encoder first: at one seed it starts as VisionPAD's does
        self.occ_head = OccupancyHead(cfg.voxel_channels, cfg.occ_hidden, cfg.grid_min, cfg.grid_max, cfg.grid_dims)

    def forward(self, batch: dict) -> dict:
        volume, _ = self.encode_batch(batch)
        return {"volume": volume, "occ_features": self.occ_head.features(volume)}
