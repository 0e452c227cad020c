"""Map segmentation fine-tuning: the encoder + the BEV map head (``model.map_head``), trained on the map layers of
the labelled key frames rasterised on the canvas (``datasets.fields.MapLayers``); loss ``losses.map``."""

from __future__ import annotations

from visionpad.config import Config
from visionpad.losses.map import map_losses
from visionpad.map.canvas import parse_canvas

from ...datasets import MapLayers
from ..map_pictures import write_training_preview
from .base import FinetuneTask


def map_field(cfg: Config) -> MapLayers:
    return MapLayers(parse_canvas(cfg.map_canvas), tuple(cfg.grid_min), tuple(cfg.grid_max))


class MapTask(FinetuneTask):
    name = "map"
    progress_keys = ("total", "focal")

    def dataset_fields(self, cfg):
        return (map_field(cfg),)

    def losses(self, net, batch):
        o = net(batch)
        m = batch["map"]
        return map_losses(o["map_logits"], m["masks"], m["in_grid"], self.cfg.map_focal_gamma, self.cfg.w_map), o

    def preview(self, path, batch, outputs):
        write_training_preview(path, batch, outputs, parse_canvas(self.cfg.map_canvas))
