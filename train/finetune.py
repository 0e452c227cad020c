"""``visionpad finetune``: the pre-trained encoder + a task head, trained on a fixed, nested fraction of the
labelled training scenes, on the shared loop (``train.loop``). ``--task detection``: a BEV detection head
(this module); ``--task occupancy``: a per-voxel Occ3D head (``train.finetune_occupancy``).

The label fraction is a scene subset chosen exactly as pre-training subsets are (sha256 of
``labels_seed:scene_token``; 0.1 of the scenes is a prefix of 0.25, ...), taken from the training
split only (``train_split``, resolved by ``datasets.splits.resolve_train_split``: default the devkit's
train split of the shards' version), so it never contains a val scene. Samples are key frames
(the ones with annotations).
"""

from __future__ import annotations

from visionpad.config import Config, ConfigError
from visionpad.datasets import AdjacentFrameDataset, AugmentConfig
from visionpad.datasets.splits import resolve_train_split
from visionpad.detection.targets import batch_targets
from visionpad.model.detector import Detector
from visionpad.train.init import load_encoder
from visionpad.train.loop import Task, run_training


def build_finetune_dataset(cfg: Config, shards: str, rank: int, world: int, verify: str = "sha256",
                           occupancy: bool = False):
    aug = AugmentConfig(bev_rot_deg=cfg.bev_rot_deg, bev_flip=cfg.bev_flip)
    return AdjacentFrameDataset(shards, subset=cfg.labels, subset_seed=cfg.labels_seed, seed=cfg.seed, shuffle=True,
                                offsets=(), augment=aug, split=resolve_train_split(cfg.train_split, shards),
                                anchor="keyframes", batch_size=cfg.batch_size, world_size=world, rank=rank,
                                with_boxes=not occupancy, with_occupancy=occupancy, verify=verify,
                                decode_min_size=cfg.decode_min_size(), history=cfg.history_offsets())


def check_init(cfg: Config) -> None:
    if not cfg.init:
        raise ConfigError("fine-tuning needs --init: a pre-training checkpoint, or 'scratch'")


def model_and_data(cfg: Config, model_cls, shards: str, rank: int, world: int, occupancy: bool = False):
    """A task's model (the encoder from ``--init`` unless 'scratch') and its labelled training dataset."""
    model = model_cls(cfg)
    if cfg.init != "scratch":
        load_encoder(model, cfg.init, cfg)
    ds = build_finetune_dataset(cfg, shards, rank, world, occupancy=occupancy)
    return model, ds


def detection_task(cfg: Config, shards: str):
    """The loop's task builder for detection fine-tuning."""
    check_init(cfg)

    def build(cfg, rank, world, device):
        model, ds = model_and_data(cfg, Detector, shards, rank, world)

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


def run_finetune(cfg: Config, shards: str, out: str, resume: bool = False, on_step=None,
                 overwrite: bool = False) -> dict:
    from visionpad.train.finetune_occupancy import occupancy_task

    builders = {"detection": detection_task, "occupancy": occupancy_task}
    if cfg.task not in builders:
        raise ConfigError(f"fine-tuning task {cfg.task!r} is not available (tasks: {', '.join(builders)})")
    return run_training(cfg, builders[cfg.task](cfg, shards), out, resume=resume, on_step=on_step, overwrite=overwrite)
