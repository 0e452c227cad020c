"""AdamW with a backbone learning-rate multiplier and a warm-up + cosine schedule (UniPAD/VisionPAD recipe)."""

from __future__ import annotations

import logging
import math

import torch

logger = logging.getLogger(__name__)

WARMUP_START_RATIO = 1.0 / 3.0  # linear warm-up from lr/3, as the mmcv configs of the anchors


def backbone_lr_notice(cfg) -> str | None:
    """The one-line warning for a backbone that starts from random weights yet learns at a fraction of the rate (the
    light and paper presets' 0.1 assumes the paper's ImageNet start, config ``backbone_init``), else None."""
    if cfg.backbone_lr_mult < 1 and not cfg.backbone_init and cfg.init in ("", "scratch"):
        return (f"backbone_lr_mult={cfg.backbone_lr_mult:g} (preset {cfg.preset}) with no backbone_init: the randomly "
                "initialised backbone learns at that fraction of lr; set backbone_init=FILE (ImageNet weights) or "
                "backbone_lr_mult=1")
    return None


def make_optimizer(model, cfg) -> torch.optim.Optimizer:
    notice = backbone_lr_notice(cfg)
    if notice:
        logger.warning("%s", notice)
    backbone, rest = [], []
    for n, p in model.named_parameters():
        if p.requires_grad:
            (backbone if n.startswith("backbone.") else rest).append(p)
    groups = [{"params": backbone, "lr": cfg.lr * cfg.backbone_lr_mult, "name": "backbone"},
              {"params": rest, "lr": cfg.lr, "name": "rest"}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=cfg.lr, weight_decay=cfg.weight_decay)


def lr_factor(step: int, total: int, warmup: int, min_ratio: float) -> float:
    """Multiplier of the base lr at ``step`` (0-based) of ``total``."""
    if warmup > 0 and step < warmup:
        return WARMUP_START_RATIO + (1 - WARMUP_START_RATIO) * step / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * t))


def make_scheduler(opt, cfg, total_steps: int):
    return torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, total_steps, cfg.warmup_steps, cfg.min_lr_ratio))
