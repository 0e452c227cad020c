"""``visionpad finetune``: the pre-trained encoder + the head of a downstream task of the registry (``tasks``), trained on a
fixed, nested fraction of the labelled training scenes, on the shared recipe.

The label fraction (config ``subset``, ``--labels``) is a scene subset chosen exactly as pre-training subsets are
(sha256 of ``subset_seed:scene_token``; 0.1 of the scenes is a prefix of 0.25, ...), taken from the training
split only (``train_split``, resolved by ``shards.splits.resolve_train_split``: default the devkit's train split
of the shards' version), so it never contains a val scene. Samples are key frames (the ones with annotations).
"""

from __future__ import annotations

from visionpad.config import Config, ConfigError

from .recipe import run_training
from .tasks import check_config, finetune_task_names, get_task


def run_finetune(cfg: Config, shards: str, out: str, resume: bool = False, on_step=None,
                 overwrite: bool = False) -> dict:
    if cfg.task not in finetune_task_names():
        raise ConfigError(f"fine-tuning task {cfg.task!r} is not available (tasks: {', '.join(finetune_task_names())})")
    check_config(cfg)
    return run_training(cfg, get_task(cfg.task)(shards), out, resume=resume, on_step=on_step, overwrite=overwrite)
