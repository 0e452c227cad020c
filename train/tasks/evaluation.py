"""The one evaluation loop of the downstream tasks (``visionpad evaluate --task NAME``, validation during training,
the data-efficiency experiment): the checkpoint's model, the split (default: the val split of the shards' version),
every key frame of it in stored order through the task's :class:`Scorer`, pictures of the first few, then
OUT/metrics.json and the run's TensorBoard events. A task supplies only its scorer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from visionpad.io_utils import atomic_write_json, write_png
from visionpad.safe_paths import redact, safe_child
from visionpad.shards.splits import default_splits

from ...datasets import StreamingLoader
from .. import build
from ..encoder_init import load_trained
from ..run_folder import own_subfolder, trained_scenes_scored
from ..tensorboard_log import log_evaluation


class Scorer:
    """A task's side of the loop: one key frame's prediction scored (:meth:`add`), drawn (:meth:`picture`), and
    the result after the last one (:meth:`finish`)."""

    def __init__(self, model, cfg, ds, split: str, dataroot: str | None = None):
        # dataroot: this machine's copy of the shards' dataroot (None: the path index.json records)
        self.model, self.cfg, self.ds, self.split, self.dataroot = model, cfg, ds, split, dataroot

    def add(self, batch: dict) -> None:
        raise NotImplementedError

    def picture(self, batch: dict, folder: Path) -> None:
        """PNGs of the key frame ``add`` has just scored, in ``folder`` (:meth:`write_pictures`)."""

    def first_camera(self, batch: dict) -> tuple[np.ndarray, str]:
        """(RGB uint8 [H, W, 3] image, channel) of the sample's first camera, the one the pictures show."""
        img = (batch["images"][0, 0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        return img, self.ds.channels[0]

    def write_pictures(self, batch: dict, folder: Path, bev: np.ndarray, camera: np.ndarray) -> None:
        """FOLDER/<sample token>_bev.png and FOLDER/<sample token>_<first channel>.png, named from the shards' names
        only through ``safe_child`` (a path that stays under FOLDER)."""
        tok = batch["sample_token"][0]
        write_png(safe_child(folder, f"{tok}_bev", suffix=".png"), bev)
        write_png(safe_child(folder, f"{tok}_{self.ds.channels[0]}", suffix=".png"), camera)

    def finish(self, out_dir: Path, max_samples: int | None) -> dict:
        """The result's entries after the split's frames (checkpoint, shards and split are the loop's)."""
        raise NotImplementedError

    def logged(self, res: dict) -> dict | None:
        """The metrics of ``res`` that go into the run's TensorBoard events; None: the result is partial, and
        neither metrics.json nor the events are written."""
        raise NotImplementedError


def evaluation_split(shards: str, split: str | None) -> str:
    split = split or default_splits(shards)[1]
    if split is None:
        raise ValueError(f"{redact(shards)}: no default evaluation split for this nuScenes version; pass --split")
    return split


@torch.no_grad()
def run_evaluation(task, checkpoint, shards: str, split: str | None = None, out_dir=None, max_samples=None,
                   pictures: int = 4, progress=None, dataroot: str | None = None) -> dict:
    """Score ``checkpoint`` (a fine-tune of ``task``, a Task class) on every key frame of ``split``; writes
    OUT/metrics.json and OUT/pictures/*.png (OUT defaults to RUN/eval_<task>_<split>)."""
    model, cfg = load_trained(checkpoint, task.name, "cpu")
    split = evaluation_split(shards, split)
    out_dir = Path(out_dir) if out_dir else own_subfolder(Path(checkpoint).resolve().parent.parent,
                                                          f"eval_{task.name}_{split}")
    ds = build.dataset(cfg, shards, "evaluate", fields=task.dataset_fields(cfg), split=split)
    trained_scenes_scored(checkpoint, ds.scene_names)
    scorer = task.scorer(model, cfg, ds, split, dataroot)
    for n, batch in enumerate(StreamingLoader(ds)):
        scorer.add(batch)
        if n < pictures:
            scorer.picture(batch, out_dir / "pictures")
        if progress:
            progress()
        if max_samples and n + 1 >= max_samples:
            break
    out_dir.mkdir(parents=True, exist_ok=True)
    res = {"checkpoint": str(checkpoint), "shards": redact(shards), "split": split, **scorer.finish(out_dir, max_samples)}
    logged = scorer.logged(res)
    if logged is not None:
        atomic_write_json(out_dir / "metrics.json", res)
        log_evaluation(checkpoint, logged, f"eval/{task.name}/{split}/")
    return res
