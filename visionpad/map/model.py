"""The downstream map segmentation model: the pre-training encoder (same parameter names) + a BEV head."""

from __future__ import annotations

from visionpad.map.canvas import Canvas
from visionpad.model.encoder import EncoderSpec, VolumeEncoder
from visionpad.map.head import MapHead


class MapModel(VolumeEncoder):
    def __init__(self, encoder: EncoderSpec, canvas: Canvas, hidden: int = 32):
        super().__init__(encoder)  # the encoder first: at one seed it starts as VisionPAD's does
        e = encoder
        self.map_head = MapHead(e.voxel_channels, e.grid_dims[2], hidden, e.grid_min, e.grid_max, canvas)

    def forward(self, batch: dict) -> dict:
        volume, _ = self.encode_batch(batch)
        return {"volume": volume, "map_logits": self.map_head(volume)}
