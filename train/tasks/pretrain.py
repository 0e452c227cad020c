"""Self-supervised pre-training: VisionPAD's renders of the current and the adjacent frames and their losses
(``visionpad.losses.pretrain``)."""

from __future__ import annotations

from pathlib import Path

import torch

from visionpad.config import Config
from visionpad.losses.pretrain import pretrain_losses

from .. import build
from ..checkpoint import load_checkpoint
from ..previews import write_preview
from .base import Task


class PretrainTask(Task):
    name = "pretrain"
    progress_keys = ("total", "img", "vel", "pc")

    def __init__(self, shards: str, init_checkpoint=None):
        super().__init__(shards)
        self.init_checkpoint = init_checkpoint  # another run's full model (not its optimizer state)

    def build_model(self, cfg: Config):
        model = build.pretrain_model(cfg)
        if self.init_checkpoint is not None:
            model.load_state_dict(load_checkpoint(Path(self.init_checkpoint))["model"])
        return model

    def build_dataset(self, cfg, rank, world, global_batch=None):
        ds = super().build_dataset(cfg, rank, world, global_batch)
        if len(ds) == 0:
            raise ValueError(f"{self.shards}: no training sample (subset {cfg.subset}, split {cfg.train_split!r})")
        return ds

    def setup(self, cfg, model, dataset, device):
        super().setup(cfg, model, dataset, device)
        self.loss_spec = build.loss_spec(cfg)

    def losses(self, net, batch):
        o = net(batch)
        diag = {}
        L = pretrain_losses(self.loss_spec, batch, o, diag)
        return L, {**o, **diag}

    def preview(self, path, batch, outputs):
        if "rays" in outputs:  # the volume arm trains on patches: its preview renders every pixel of the batch
            was = self.model.training
            self.model.eval()
            with torch.no_grad():
                outputs = self.model(batch, with_adjacent=False)
            self.model.train(was)
        write_preview(path, batch, outputs, self.cfg)
