"""``visionpad pretrain``: the self-supervised pre-training recipe on the shared loop (``train.loop``)."""

from __future__ import annotations

from pathlib import Path

from visionpad.config import Config
from visionpad.datasets import AdjacentFrameDataset, AugmentConfig
from visionpad.datasets.splits import resolve_train_split
from visionpad.losses.pretrain import pretrain_losses
from visionpad.model import VisionPAD
from visionpad.train.checkpoint import load_checkpoint
from visionpad.train.loop import Task, run_training
from visionpad.train.previews import write_preview


def build_dataset(cfg: Config, shards: str, rank: int, world: int) -> AdjacentFrameDataset:
    offsets = tuple(sorted(set(cfg.offsets) | ({cfg.warp_offset} if cfg.use_velocity else set())))
    aug = AugmentConfig(bev_rot_deg=cfg.bev_rot_deg, mask_ratio=cfg.mask_ratio, mask_patch=cfg.mask_patch)
    return AdjacentFrameDataset(shards, subset=cfg.subset, subset_seed=cfg.subset_seed, seed=cfg.seed, shuffle=True,
                                offsets=offsets, augment=aug, split=resolve_train_split(cfg.train_split, shards),
                                anchor=cfg.anchor,
                                batch_size=cfg.batch_size,
                                world_size=world, rank=rank,
                                decode_min_size=cfg.decode_min_size(), history=cfg.history_offsets(),
                                lidar_depth_size=cfg.render_size if cfg.w_lidar_depth > 0 else None)


def run_pretrain(cfg: Config, shards: str, out: str, resume: bool = False, on_step=None, init_checkpoint=None,
                 overwrite: bool = False) -> dict:
    """Train; returns a summary. ``on_step(step, total, record)`` is called after every optimizer step.
    ``init_checkpoint`` starts from another run's full model (its optimizer state is not taken)."""

    def build(cfg, rank, world, device):
        model = VisionPAD(cfg)
        if init_checkpoint is not None:
            model.load_state_dict(load_checkpoint(Path(init_checkpoint))["model"])
        ds = build_dataset(cfg, shards, rank, world)
        if len(ds) == 0:
            raise ValueError(f"{shards}: no training sample (subset {cfg.subset}, split {cfg.train_split!r})")

        def losses(net, batch):
            o = net(batch)
            diag = {}
            L = pretrain_losses(cfg, batch, o, diag)  # looked up at call time (tests substitute it)
            return L, {**o, **diag}

        return Task(model, ds, losses, lambda path, batch, o: write_preview(path, batch, o, cfg))

    return run_training(cfg, build, out, resume=resume, on_step=on_step, overwrite=overwrite)
