"""``visionpad finetune --task detection``: the pre-trained encoder + a BEV detection head, trained on a
fixed, nested fraction of the labelled training scenes, on the shared loop (``train.loop``).

The label fraction is a scene subset chosen exactly as pre-training subsets are (sha256 of
``labels_seed:scene_token``; 0.1 of the scenes is a prefix of 0.25, ...), taken from the training
split only (``train_split``; default the devkit's train split of the shards' version: ``mini_train``
for v1.0-mini, ``train`` for v1.0-trainval), so it never contains a val scene. Samples are key frames
(the ones with annotations).
"""

from __future__ import annotations

from visionpad.config import Config, ConfigError
from visionpad.datasets import AdjacentFrameDataset, AugmentConfig
from visionpad.datasets.shards import ShardSource
from visionpad.detection.targets import batch_targets
from visionpad.model.detector import Detector
from visionpad.train.init import load_encoder
from visionpad.train.loop import Task, run_training

SPLITS_OF_VERSION = {"v1.0-mini": ("mini_train", "mini_val"), "v1.0-trainval": ("train", "val")}


def default_splits(shards: str) -> tuple[str | None, str | None]:
    """(train split, val split) of the devkit for the shards' nuScenes version, (None, None) if it has none."""
    version = ShardSource(shards, verify="size").index["source"].get("version", "")
    return SPLITS_OF_VERSION.get(version, (None, None))


def finetune_split(cfg: Config, shards: str) -> str | None:
    """The training split: ``cfg.train_split``, ``all`` for every scene, or the version's train split."""
    if cfg.train_split == "all":
        return None
    return cfg.train_split or default_splits(shards)[0]


def build_finetune_dataset(cfg: Config, shards: str, rank: int, world: int, verify: str = "sha256"):
    aug = AugmentConfig(bev_rot_deg=cfg.bev_rot_deg, bev_flip=cfg.bev_flip)
    return AdjacentFrameDataset(shards, subset=cfg.labels, subset_seed=cfg.labels_seed, seed=cfg.seed, shuffle=True,
                                offsets=(), augment=aug, split=finetune_split(cfg, shards), anchor="keyframes",
                                batch_size=cfg.batch_size, world_size=world, rank=rank, with_boxes=True,
                                verify=verify)


def detection_task(cfg: Config, shards: str):
    """The loop's task builder for detection fine-tuning."""
    if not cfg.init:
        raise ConfigError("fine-tuning needs --init: a pre-training checkpoint, or 'scratch'")

    def build(cfg, rank, world, device):
        model = Detector(cfg)
        if cfg.init != "scratch":
            load_encoder(model, cfg.init, cfg)
        ds = build_finetune_dataset(cfg, shards, rank, world, verify="sha256" if rank == 0 else "size")

        def losses(net, batch):
            o = net(batch)
            t = batch_targets(batch["boxes"], cfg.grid_min, cfg.grid_max, cfg.grid_dims, cfg.det_min_overlap,
                              cfg.det_min_radius, device=o["heatmap"].device)
            return model.det_head.losses(o, t), o

        def preview(path, batch, o):
            from visionpad.train.detection_pictures import write_training_preview

            write_training_preview(path, batch, o, model.det_head, cfg)

        return Task(model, ds, losses, preview)

    return build


def run_finetune(cfg: Config, shards: str, out: str, resume: bool = False, on_step=None) -> dict:
    if cfg.task != "detection":
        raise ConfigError(f"fine-tuning task {cfg.task!r} is not available (tasks: detection)")
    return run_training(cfg, detection_task(cfg, shards), out, resume=resume, on_step=on_step)
