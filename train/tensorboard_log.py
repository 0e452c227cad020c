"""TensorBoard event files of a run (``RUN/tensorboard``; ``tensorboard --logdir runs`` shows every run): each
scalar of metrics.jsonl at its step, the preview PNGs, evaluation metrics, and the config as hparams and text.

Optional: it needs the ``tensorboard`` package (``pip install visionpad[tensorboard]``); without it one notice is
logged and metrics.jsonl stays the record. Config key ``tensorboard`` turns it off. A resumed run's writer purges the
events after the checkpoint's step (``purge_step``), as metrics.jsonl drops its lines after it.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from .run_folder import TENSORBOARD_NAME, own_subfolder

logger = logging.getLogger(__name__)
FOLDER = TENSORBOARD_NAME
_NOTICED: set = set()
# metrics.jsonl fields that are not scalars of the run's curves
NOT_SCALARS = ("step", "epoch", "skipped")


def available() -> bool:
    try:
        import tensorboard  # noqa: F401 - only whether it is installed
    except ImportError:
        return False
    return True


def scalar_items(record: dict, prefix: str = "train/"):
    """(tag, value) of every finite number of a metrics record (its ``step`` is the x axis)."""
    for k, v in record.items():
        if k in NOT_SCALARS or isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            continue
        yield prefix + k, float(v)


class TensorBoardLog:
    """A SummaryWriter on ``RUN/tensorboard``, or nothing (``enabled`` False, or no tensorboard package)."""

    def __init__(self, run: Path, enabled: bool = True, purge_step: int | None = None):
        self.writer = None
        if not enabled:
            return
        if not available():
            if "missing" not in _NOTICED:
                _NOTICED.add("missing")
                logger.warning("tensorboard is not installed (pip install visionpad[tensorboard]): no event files, "
                               "metrics.jsonl holds the run's record")
            return
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(own_subfolder(run, FOLDER)), purge_step=purge_step)

    def config(self, cfg_dict: dict) -> None:
        """The resolved config as hparams (every key; tuples as text) and as one JSON text entry."""
        if self.writer is None:
            return
        from torch.utils.tensorboard.summary import hparams

        hp = {k: v if isinstance(v, (int, float, str, bool)) else str(v) for k, v in cfg_dict.items()}
        for summary in hparams(hp, {"train/total": float("nan")}):  # written into this run's own event file
            self.writer.file_writer.add_summary(summary)
        self.writer.add_text("config", "```\n" + json.dumps(cfg_dict, indent=1) + "\n```", 0)

    def scalars(self, record: dict, step: int, prefix: str = "train/") -> None:
        if self.writer is None:
            return
        for tag, v in scalar_items(record, prefix):
            self.writer.add_scalar(tag, v, step)

    def image(self, tag: str, png: Path, step: int) -> None:
        """A PNG the run wrote (a preview), as an RGB image."""
        if self.writer is None or not Path(png).exists():
            return
        import cv2

        img = cv2.imread(str(png), cv2.IMREAD_COLOR)
        if img is not None:
            self.writer.add_image(tag, img[:, :, ::-1].copy(), step, dataformats="HWC")

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def log_evaluation(checkpoint, metrics: dict, prefix: str) -> None:
    """Evaluation metrics of a checkpoint inside a run folder (RUN/checkpoints/x.pt) into that run's TensorBoard
    events, at the checkpoint's step: every finite number of ``metrics`` (nested keys joined by '/')."""
    from .checkpoint import load_checkpoint

    run = Path(checkpoint).resolve().parent.parent
    if not (run / "config.json").exists():
        return
    enabled = json.loads((run / "config.json").read_text()).get("tensorboard", True)
    log = TensorBoardLog(run, enabled)
    if log.writer is None:
        return
    step = int(load_checkpoint(checkpoint).get("step", 0))

    def flat(d, p):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from flat(v, f"{p}{k}/")
            elif isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v):
                yield f"{p}{k}", float(v)

    for tag, v in flat(metrics, prefix):
        log.writer.add_scalar(tag, v, step)
    log.close()
