"""Detection fine-tuning: the encoder + a BEV CenterPoint head (``model.detection_head``), targets from the boxes
of the labelled key frames (``visionpad.detection.targets``)."""

from __future__ import annotations

from visionpad.detection.targets import batch_targets

from ...datasets import Boxes
from ..detection_pictures import write_training_preview
from .base import FinetuneTask


class DetectionTask(FinetuneTask):
    name = "detection"
    progress_keys = ("total", "heatmap", "reg")
    fields = (Boxes(),)

    def losses(self, net, batch):
        cfg = self.cfg
        o = net(batch)
        t = batch_targets(batch["boxes"], cfg.grid_min, cfg.grid_max, cfg.grid_dims, cfg.det_min_overlap,
                          cfg.det_min_radius, device=o["heatmap"].device)
        return self.model.det_head.losses(o, t), o

    def preview(self, path, batch, outputs):
        write_training_preview(path, batch, outputs, self.model.det_head, self.cfg)
