"""What a task declares, once, in its folder ``train/tasks/<name>/`` (its ``TASK``): the model, the dataset
fields, the losses and a preview the shared recipe (``train.recipe``) trains with; the evaluation
``visionpad evaluate`` runs on the shared loop (``tasks.evaluation``); the validator that picks best.pt during
training; and what the data-efficiency experiment reports (the result keys, headline metrics, table columns, the
convergence tolerance). The recipe, the CLI, validation and the experiment read these attributes and nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

from ...datasets.streams import as_streams


@dataclass(frozen=True)
class Validator:
    """Validation during training (config ``eval_every``): the task's evaluation reduced to ``val_*`` values."""
    metric: str                       # the val_* key that picks best.pt
    higher_is_better: bool
    default_samples: int | None       # eval_max_samples=-1: the split's first N key frames (None = all of them)


class Task:
    name = ""                           # the folder's name and config key ``task``
    summary = ""                        # one line for the CLI's help
    progress_keys: tuple = ("total",)   # loss terms the CLI's progress bar shows
    fields: tuple = ()                  # the dataset fields of its samples (``datasets.fields``)
    validator: Validator | None = None

    def __init__(self, shards):
        """``shards``: a shard folder, or the run's training streams (``datasets.streams.as_streams``: several
        folders, ``PATH:REPEAT``, a mixture file); validation and evaluation read the first."""
        self.streams = as_streams(shards)
        self.shards = self.streams[0].source
        self.cfg = None

    # -- what the recipe trains
    @classmethod
    def model(cls, cfg):
        """The task's model, freshly initialised (weights from torch's current seed)."""
        raise NotImplementedError

    def build_model(self, cfg):
        """The model a run trains, after the recipe seeded torch (its initial weights are a function of
        ``cfg.seed``); default: :meth:`model`."""
        return self.model(cfg)

    @classmethod
    def check_config(cls, cfg) -> None:
        """Checks of the task's own keys that need the task's package (a ConfigError naming the key)."""

    @classmethod
    def dataset_fields(cls, cfg) -> tuple:
        """The dataset fields of this task's samples under ``cfg`` (default: ``fields``)."""
        return cls.fields

    def build_dataset(self, cfg, rank: int, world: int, global_batch: int | None = None):
        from .. import build

        return build.dataset(cfg, self.shards, "train", fields=self.dataset_fields(cfg), rank=rank, world=world,
                             global_batch=global_batch, streams=self.streams)

    def setup(self, cfg, model, dataset, device) -> None:
        """Called once model and dataset exist (on the run's device); the config the losses and previews use."""
        self.cfg, self.model, self.device = cfg, model, device

    def losses(self, net, batch: dict) -> tuple[dict, dict]:
        """(loss terms with "total", outputs for the preview) of one batch; ``net`` may be DDP-wrapped."""
        raise NotImplementedError

    def preview(self, path, batch: dict, outputs: dict) -> None:
        """Write a PNG of this step (rank 0, every ``preview_every`` steps)."""

    # -- what ``visionpad evaluate`` and validation run
    @classmethod
    def evaluate(cls, checkpoint, shards: str, split: str | None = None, out_dir=None, max_samples=None,
                 pictures: int = 4, progress=None, dataroot: str | None = None) -> dict:
        """Score a checkpoint of this task on ``split``; returns the metrics (also written to OUT/metrics.json)."""
        raise NotImplementedError

    @classmethod
    def evaluation_errors(cls) -> tuple:
        """The exceptions its evaluation reports as one line, besides ValueError and the shard errors."""
        return ()

    @classmethod
    def format_result(cls, res: dict) -> str:
        """The evaluation's result as the lines the CLI prints."""
        raise NotImplementedError

    @classmethod
    def validation_scores(cls, checkpoint, shards, split, max_samples, out_dir) -> dict:
        """{val_*: float} of a checkpoint (the validator's metric among them)."""
        raise NotImplementedError


class FinetuneTask(Task):
    """A downstream task: the encoder from ``init`` (a pre-training checkpoint, an export, or 'scratch'), a head,
    labels; scored on the shared evaluation loop (``tasks.evaluation``) by its ``scorer``."""

    scorer = None                 # a tasks.evaluation.Scorer subclass

    @classmethod
    def evaluate(cls, checkpoint, shards: str, split: str | None = None, out_dir=None, max_samples=None,
                 pictures: int = 4, progress=None, dataroot: str | None = None) -> dict:
        """Score a fine-tune of this task on every key frame of ``split`` (default: the version's val split);
        writes OUT/metrics.json and OUT/pictures/*.png (OUT defaults to RUN/eval_<task>_<split>); ``dataroot``:
        this machine's copy of the shards' dataroot, where the scorer reads it (default: the recorded path)."""
        from .evaluation import run_evaluation

        return run_evaluation(cls, checkpoint, shards, split, out_dir, max_samples, pictures, progress, dataroot)

    # the data-efficiency experiment (``train.data_efficiency``)
    title = ""                    # what its report calls the task
    tag = ""                      # the prefix of its run names
    result_keys: tuple = ()       # (key of the result, what it scores): the parts of a result reported, the first leads
    headline: tuple = ()          # the metrics the verdicts and the plot use (keys of ``table_columns``)
    converged_tol = 0.0           # schedule=converge: held-out spread of the validator's metric that counts as flat
    class_table: str | None = None  # the per-class key of a result view tabled by the report (None: no table)

    def build_model(self, cfg):
        """The encoder + this task's head (:meth:`model`), the encoder's weights from ``cfg.init``."""
        from visionpad.config import ConfigError

        from ..encoder_init import load_encoder

        if not cfg.init:
            raise ConfigError("fine-tuning needs --init: a pre-training checkpoint, or 'scratch'")
        model = self.model(cfg)
        if cfg.init != "scratch":
            load_encoder(model, cfg.init, cfg)
        return model

    @staticmethod
    def table_columns(view: dict) -> dict:
        """The report's columns of one run's result view {column: value}."""
        raise NotImplementedError

    @staticmethod
    def frames_of(view: dict) -> int:
        """How many scored key frames a result view's ``frame_records`` hold (0: none kept)."""
        return 0

    @staticmethod
    def resampled(view: dict, weights) -> dict:
        """{headline metric: value} of a result view re-scored with its key frames drawn ``weights`` [F] times
        (integers; the experiment's bootstrap over val frames); a headline metric missing here is bootstrapped over
        seeds alone."""
        return {}
