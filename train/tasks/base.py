"""What a training task gives the shared recipe (``train.recipe``): its model, its dataset, its losses and a
preview. A new downstream task is a targets/metrics module (``visionpad/<task>/``), a head (``visionpad/model/``)
and one subclass of :class:`FinetuneTask` here."""

from __future__ import annotations

from visionpad.config import Config, ConfigError

from .. import build
from ..init import load_encoder


class Task:
    name = ""
    progress_keys: tuple = ("total",)   # loss terms the CLI's progress bar shows
    fields: tuple = ()                  # the dataset fields of its samples (``datasets.fields``)

    def __init__(self, shards: str):
        self.shards = shards
        self.cfg: Config | None = None

    def build_model(self, cfg: Config):
        """The model, after the recipe seeded torch (its initial weights are a function of ``cfg.seed``)."""
        return build.model(cfg)

    def dataset_fields(self, cfg: Config) -> tuple:
        """The dataset fields of this task's samples under ``cfg`` (default: ``fields``)."""
        return self.fields

    def build_dataset(self, cfg: Config, rank: int, world: int, global_batch: int | None = None):
        return build.dataset(cfg, self.shards, "train", fields=self.dataset_fields(cfg), rank=rank, world=world,
                             global_batch=global_batch)

    def setup(self, cfg: Config, model, dataset, device) -> None:
        """Called once model and dataset exist (on the run's device); the config the losses and previews use."""
        self.cfg, self.model, self.device = cfg, model, device

    def losses(self, net, batch: dict) -> tuple[dict, dict]:
        """(loss terms with "total", outputs for the preview) of one batch; ``net`` may be DDP-wrapped."""
        raise NotImplementedError

    def preview(self, path, batch: dict, outputs: dict) -> None:
        """Write a PNG of this step (rank 0, every ``preview_every`` steps)."""


class FinetuneTask(Task):
    """A downstream task: the encoder from ``init`` (a pre-training checkpoint, or 'scratch'), a head, labels."""

    def build_model(self, cfg: Config):
        if not cfg.init:
            raise ConfigError("fine-tuning needs --init: a pre-training checkpoint, or 'scratch'")
        model = build.model(cfg)
        if cfg.init != "scratch":
            load_encoder(model, cfg.init, cfg)
        return model
