"""The downstream detection model: the pre-training encoder (same parameter names) + a BEV head."""

from __future__ import annotations

from visionpad.detection.head import CenterHead
from visionpad.model.encoder import EncoderSpec, VolumeEncoder


class Detector(VolumeEncoder):
    def __init__(self, encoder: EncoderSpec, hidden: int = 64, top_k: int = 100, w_heatmap: float = 1.0,
                 w_reg: float = 0.25):
        super().__init__(encoder)  # the encoder is built first: at one seed it starts as VisionPAD's does
        e = encoder
        self.det_head = CenterHead(e.voxel_channels, e.grid_dims[2], hidden, e.grid_min, e.grid_max, e.grid_dims,
                                   top_k, w_heatmap, w_reg)

    def forward(self, batch: dict) -> dict:
        volume, _ = self.encode_batch(batch)
        return {"volume": volume, **self.det_head(volume)}
