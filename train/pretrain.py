"""``visionpad pretrain``: the self-supervised pre-training task (``tasks.pretrain``) on the shared recipe."""

from __future__ import annotations

from visionpad.config import Config

from .recipe import run_training
from .tasks.pretrain import TASK as PretrainTask


def run_pretrain(cfg: Config, shards: str, out: str, resume: bool = False, on_step=None, init_checkpoint=None,
                 overwrite: bool = False) -> dict:
    """Train; returns a summary. ``on_step(step, total, record)`` is called after every optimizer step.
    ``init_checkpoint`` starts from another run's full model (its optimizer state is not taken)."""
    return run_training(cfg, PretrainTask(shards, init_checkpoint), out, resume=resume, on_step=on_step,
                        overwrite=overwrite)
