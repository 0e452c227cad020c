"""Validation during training (config ``eval_every``, run by ``train.recipe``): per task, the evaluation that
``visionpad evaluate`` runs, reduced to the ``val_*`` values a run logs, and the one of them that picks best.pt."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class Validator:
    metric: str                       # the val_* key that picks best.pt
    higher_is_better: bool
    default_samples: int | None       # eval_max_samples=-1: the split's first N key frames (None = all of them)
    score: Callable                   # (checkpoint, shards, split, max_samples, out_dir) -> {val_*: float}


def _pretrain(checkpoint, shards, split, max_samples, out_dir):
    from .evaluate import evaluate

    lid = evaluate(checkpoint, shards, split, max_samples)["depth_lidar"]["metric"]
    return {"val_abs_rel": lid["abs_rel"], "val_a1": lid["a1"]}


def _detection(checkpoint, shards, split, max_samples, out_dir):
    from .evaluate_detection import evaluate_detection

    r = evaluate_detection(checkpoint, shards, split, out_dir, max_samples, pictures=0)
    return {"val_nds_clipped": r["clipped"]["nds"], "val_map_clipped": r["clipped"]["map"],
            "val_nds": r["official"]["nds"], "val_map": r["official"]["map"]}


def _occupancy(checkpoint, shards, split, max_samples, out_dir):
    from .evaluate_occupancy import evaluate_occupancy

    r = evaluate_occupancy(checkpoint, shards, split, out_dir, max_samples, pictures=0)
    return {"val_miou_grid": r["model_grid"]["miou"], "val_miou": r["occ3d"]["miou"],
            "val_geometry_iou_grid": r["model_grid"]["geometry_iou"]}


def _map(checkpoint, shards, split, max_samples, out_dir):
    from .evaluate_map import evaluate_map

    r = evaluate_map(checkpoint, shards, split, out_dir, max_samples, pictures=0)
    return {"val_miou_grid": r["model_grid"]["bevfusion"]["miou"],
            "val_lanes_iou_grid": r["model_grid"]["uniad"]["iou"]["lanes"],
            "val_miou": r["whole_canvas"]["bevfusion"]["miou"]}


VALIDATORS = {
    # rendered depth vs LiDAR; the evaluation renders all six cameras, so a fixed 16 key frames
    "pretrain": Validator("val_abs_rel", False, 16, _pretrain),
    # the devkit's NDS with class ranges clipped to the grid's reach (the model cannot see farther)
    "detection": Validator("val_nds_clipped", True, None, _detection),
    # Occ3D mIoU over the camera-visible voxels inside the model's grid
    "occupancy": Validator("val_miou_grid", True, None, _occupancy),
    # BEVFusion's mIoU over the canvas cells inside the model's grid
    "map": Validator("val_miou_grid", True, None, _map),
}
