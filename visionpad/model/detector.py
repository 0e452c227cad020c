"""The downstream detection model: the pre-training encoder (same parameter names) + a BEV head."""

from __future__ import annotations

from visionpad.config import Config
from visionpad.model.detection_head import CenterHead
from visionpad.model.encoder import VolumeEncoder


class Detector(VolumeEncoder):
    def __init__(self, cfg: Config):
        super().__init__(cfg)  # the encoder is built first: at one seed it starts as VisionPAD's does
        self.det_head = CenterHead(cfg.voxel_channels, cfg.grid_dims[2], cfg.det_hidden, cfg.grid_min, cfg.grid_max,
                                   cfg.grid_dims, cfg.det_top_k, cfg.w_det_heatmap, cfg.w_det_reg)

    def forward(self, batch: dict) -> dict:
        volume, _ = self.encode_batch(batch)
        return {"volume": volume, **self.det_head(volume)}
