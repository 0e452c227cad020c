"""A run folder and what it holds: ``config.json`` (resolved), ``scenes.json`` (the scenes trained on),
``metrics.jsonl`` (one line per step), ``previews/*.png`` and ``checkpoints/{last,best}.pt``."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

from visionpad.io_utils import atomic_write_bytes, remove_stale_tmp

from .checkpoint import ResumeError

logger = logging.getLogger(__name__)
METRICS_NAME = "metrics.jsonl"
SCENES_NAME = "scenes.json"
CONFIG_NAME = "config.json"
TENSORBOARD_NAME = "tensorboard"  # train.tensorboard_log writes its events here


class RunFolder:
    def __init__(self, out):
        self.root = Path(out)
        self.checkpoints = self.root / "checkpoints"
        self.previews = self.root / "previews"
        self.metrics = self.root / METRICS_NAME
        self.scenes = self.root / SCENES_NAME
        self.config = self.root / CONFIG_NAME

    def prepare(self, resume: bool, overwrite: bool) -> None:
        """A new run starts in an empty run folder: one that holds an earlier run's records (metrics.jsonl or a
        checkpoint) is refused unless ``resume`` (continue it) or ``overwrite`` (remove those records first).
        Temp files of a checkpoint write that was killed are removed either way."""
        records = [p for p in (self.metrics, self.checkpoints / "last.pt", self.checkpoints / "best.pt") if p.exists()]
        if records and not resume:
            if not overwrite:
                raise ResumeError(f"{self.root} holds an earlier run ({', '.join(p.name for p in records)}): pass "
                                  "--resume to continue it, --overwrite to start again, or choose another --out")
            for p in records:
                p.unlink()
            for p in self.previews.glob("*.png"):
                p.unlink()
        if not resume and (self.root / TENSORBOARD_NAME).is_dir():  # events of an overwritten (or unrecorded) run
            shutil.rmtree(self.root / TENSORBOARD_NAME)
        self.previews.mkdir(parents=True, exist_ok=True)
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        if remove_stale_tmp(self.checkpoints):
            logger.info("removed temp files of an interrupted checkpoint write in %s", self.checkpoints)

    def truncate_metrics(self, step: int) -> None:
        """Keep the metrics lines up to ``step`` (those written after the checkpoint a run resumes from go)."""
        if self.metrics.exists():
            keep = [ln for ln in self.metrics.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
            atomic_write_bytes(self.metrics, "".join(ln + "\n" for ln in keep).encode())


def trained_scenes_scored(checkpoint, scene_names) -> list[str]:
    """The scenes among ``scene_names`` that the run of ``checkpoint`` (RUN/checkpoints/x.pt, with
    RUN/scenes.json) trained on; logged as a warning: their scores measure memory, not generalisation."""
    path = Path(checkpoint).resolve().parent.parent / SCENES_NAME
    if not path.exists():
        return []
    try:
        trained = set(json.loads(path.read_text())["scene_names"])
    except (ValueError, KeyError):
        return []
    leak = sorted(trained & set(scene_names))
    if leak:
        logger.warning("%d evaluated scene(s) were training scenes of %s (%s): these scores are not held-out",
                       len(leak), path.parent, ", ".join(leak[:5]) + (" ..." if len(leak) > 5 else ""))
    return leak
