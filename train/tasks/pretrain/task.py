"""Self-supervised pre-training: VisionPAD's renders of the current and the adjacent frames and their losses
(``visionpad.losses.pretrain``)."""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from visionpad.config import Config
from visionpad.losses.pretrain import pretrain_losses

from ... import build
from ...checkpoint import load_checkpoint
from .pictures import write_preview
from ..base import Task, Validator

logger = logging.getLogger(__name__)
# The render's coverage: the share of rendered pixels whose opacity passes pc_alpha_threshold (the photometric term's
# own mask). No pixel covered for EMPTY_PATIENCE batches in a row means the scene representation has collapsed to empty
# space, and no term has a gradient out of it (NeuS's opacity saturates for an SDF positive along every ray; a
# Gaussian's tanh opacity is cut at 0). Healthy runs of both renderers have at most a few such batches in a row; the
# collapsed ones of benchmarks/results (pre-training arms) stay at zero for the rest of the run.
EMPTY_PATIENCE = 20


class CollapseWatch:
    """Counts batches in a row in which no rendered pixel is covered (one per step without gradient accumulation);
    warns once when they reach ``patience``."""

    def __init__(self, patience: int | None = None):
        self.patience, self.in_row, self.warned = patience or EMPTY_PATIENCE, 0, False

    def update(self, coverage: float) -> bool:
        """True on the batch the warning is given."""
        self.in_row = self.in_row + 1 if coverage <= 0 else 0
        if self.in_row >= self.patience and not self.warned:
            self.warned = True
            logger.warning("no rendered pixel has been covered (opacity above pc_alpha_threshold) for %d batches in a "
                           "row: the scene representation has collapsed to empty space and no loss term can bring it "
                           "back; start again (another seed, a longer warm-up or a lower lr)", self.in_row)
            return True
        return False


class PretrainTask(Task):
    name = "pretrain"
    summary = "self-supervised pre-training: renders of the current and adjacent frames (visionpad pretrain)"
    progress_keys = ("total", "img", "vel", "pc")
    # rendered depth vs LiDAR; the evaluation renders every camera, so a fixed 16 key frames
    validator = Validator("val_abs_rel", False, 16)

    def __init__(self, shards: str, init_checkpoint=None):
        super().__init__(shards)
        self.init_checkpoint = init_checkpoint  # another run's full model (not its optimizer state)

    @classmethod
    def model(cls, cfg: Config):
        return build.pretrain_model(cfg)

    def build_model(self, cfg: Config):
        model = self.model(cfg)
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
        self.watch = CollapseWatch()

    def losses(self, net, batch):
        o = net(batch)
        diag = {}
        L = pretrain_losses(self.loss_spec, batch, o, diag)
        alpha = (o["rays"]["alpha"] if "rays" in o else o["alpha"]).detach()   # [B,V,P,9] rays or [B,V,1,H,W]
        L["coverage"] = (alpha > self.loss_spec.pc_alpha_threshold).float().mean()   # logged, not a loss term
        self.watch.update(float(L["coverage"]))
        return L, {**o, **diag}

    def preview(self, path, batch, outputs):
        if "rays" in outputs:  # the volume arm trains on patches: its preview renders every pixel of the batch
            was = self.model.training
            self.model.eval()
            with torch.no_grad():
                outputs = self.model(batch, with_adjacent=False)
            self.model.train(was)
        write_preview(path, batch, outputs, self.cfg)

    @classmethod
    def evaluate(cls, checkpoint, shards, split=None, out_dir=None, max_samples=None, pictures=4, progress=None,
                 dataroot=None):
        """Depth, image and velocity metrics (``visionpad evaluate --task depth``; no pictures, no OUT)."""
        from .evaluation import evaluate

        return evaluate(checkpoint, shards, split, max_samples, dataroot=dataroot, progress=progress)

    @classmethod
    def format_result(cls, res):
        from .evaluation import format_table

        return format_table(res)

    @classmethod
    def validation_scores(cls, checkpoint, shards, split, max_samples, out_dir):
        lid = cls.evaluate(checkpoint, shards, split, max_samples=max_samples)["depth_lidar"]["metric"]
        return {"val_abs_rel": lid["abs_rel"], "val_a1": lid["a1"]}
