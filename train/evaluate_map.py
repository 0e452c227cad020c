"""``visionpad evaluate --task map``: predictions on every mapped key frame of a split, scored with the BEVFusion
protocol (IoU per class at thresholds 0.35-0.65 and the best of them, mean over classes) and the UniAD protocol
(lanes IoU: the union of the thing classes at 0.5; drivable IoU; each thing class), once over the whole canvas and
once over the cells inside the model's grid (outside it the model has no features and predicts nothing). Plus BEV
and camera pictures. See ``visionpad.map.metrics``."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from visionpad.io_utils import atomic_write_json, write_png
from visionpad.map.canvas import parse_canvas
from visionpad.map.classes import BEVFUSION_CLASSES, MAP_CLASSES, UNIAD_THINGS
from visionpad.map.metrics import BevfusionIoU, UniadIoU
from visionpad.shards.splits import default_splits

from ..datasets import StreamingLoader
from . import build
from .init import load_trained
from .map_pictures import bev_grid, camera_pair
from .run_folder import trained_scenes_scored
from .tasks.map import map_field
from .tensorboard_log import log_evaluation

logger = logging.getLogger(__name__)
BEV_IDX = [MAP_CLASSES.index(c) for c in BEVFUSION_CLASSES]
THING_IDX = [MAP_CLASSES.index(c) for c in UNIAD_THINGS]
DRIVABLE = MAP_CLASSES.index("drivable_area")
VIEWS = (("whole_canvas", "every cell of the canvas"), ("model_grid", "the cells inside the model's grid"))


@torch.no_grad()
def evaluate_map(checkpoint, shards: str, split: str | None = None, out_dir=None, max_samples=None,
                 pictures: int = 4, progress=None) -> dict:
    """Score every mapped key frame of ``split`` (default: the version's val split); writes OUT/metrics.json and
    OUT/pictures/*.png (OUT defaults to RUN/eval_map_<split>)."""
    model, cfg = load_trained(checkpoint, "map", "cpu")
    canvas = parse_canvas(cfg.map_canvas)
    split = split or default_splits(shards)[1]
    if split is None:
        raise ValueError(f"{shards}: no default evaluation split for this nuScenes version; pass --split")
    out_dir = Path(out_dir or Path(checkpoint).resolve().parent.parent / f"eval_map_{split}")
    ds = build.dataset(cfg, shards, "evaluate", fields=(map_field(cfg),), split=split)
    trained_scenes_scored(checkpoint, ds.scene_names)
    bev = {v: BevfusionIoU() for v, _ in VIEWS}
    uni = {v: UniadIoU() for v, _ in VIEWS}
    for n, batch in enumerate(StreamingLoader(ds)):
        prob = model(batch)["map_logits"][0].float().sigmoid().numpy()
        m = batch["map"]
        gt, things, in_grid = m["masks"][0].numpy(), m["uniad_things"][0].numpy(), m["in_grid"][0].numpy()
        for view, valid in (("whole_canvas", None), ("model_grid", in_grid)):
            bev[view].add(prob[BEV_IDX], gt[BEV_IDX], valid)
            uni[view].add(prob[THING_IDX], prob[DRIVABLE], things, gt[DRIVABLE], valid)
        if n < pictures:
            tok = batch["sample_token"][0]
            write_png(out_dir / "pictures" / f"{tok}_bev.png",
                      bev_grid(prob, gt, in_grid, f"{batch['scene_name'][0]} {tok[:8]}: prediction vs ground truth"))
            img = (batch["images"][0, 0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            T_ref_cam = batch["T_ego_cam"][0, 0].numpy().astype(np.float64)  # the first camera's ego pose is the ref
            write_png(out_dir / "pictures" / f"{tok}_{ds.channels[0]}.png",
                      camera_pair(img, batch["K"][0, 0].numpy(), T_ref_cam, canvas, prob, gt, ds.channels[0]))
        if progress:
            progress()
        if max_samples and n + 1 >= max_samples:
            break
    res = {"checkpoint": str(checkpoint), "shards": shards, "split": split, "frames": bev["whole_canvas"].frames,
           "canvas": {"name": cfg.map_canvas, "x": [canvas.x_min, canvas.x_max], "y": [canvas.y_min, canvas.y_max],
                      "cell_m": canvas.cell, "dims": list(canvas.dims)},
           "grid": {"model_min": list(cfg.grid_min), "model_max": list(cfg.grid_max)},
           **{view: {"bevfusion": bev[view].result(), "uniad": uni[view].result()} for view, _ in VIEWS}}
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / "metrics.json", res)
    log_evaluation(checkpoint, {v: {"miou": res[v]["bevfusion"]["miou"], "lanes_iou": res[v]["uniad"]["iou"]["lanes"]}
                                for v, _ in VIEWS}, f"eval/map/{split}/")
    return res


def _fmt(v):
    return "absent" if v is None else f"{v:.4f}"


def format_map(res: dict) -> str:
    c = res["canvas"]
    lines = [f"frames {res['frames']}  split {res['split']}  canvas {c['name']} ({c['dims'][0]}x{c['dims'][1]}, "
             f"{c['cell_m']} m)"]
    for view, label in VIEWS:
        b, u = res[view]["bevfusion"], res[view]["uniad"]
        lines.append(f"{label}: BEVFusion mIoU {_fmt(b['miou'])} (the public script's mean {_fmt(b['miou_bevfusion_script'])})"
                     f"  UniAD lanes IoU {_fmt(u['iou']['lanes'])}  drivable IoU {_fmt(u['iou']['drivable'])}")
        lines.append("  BEVFusion IoU@max per class: " + ", ".join(f"{k} {_fmt(v)}" for k, v in b["iou_per_class"].items()))
        lines.append("  UniAD IoU per thing class: " + ", ".join(f"{k} {_fmt(u['iou'][k])}" for k in UNIAD_THINGS))
        absent = sorted(set(b["absent_classes"]) | set(u["absent_classes"]))
        if absent:
            lines.append(f"  absent from the ground truth (not averaged): {', '.join(absent)}")
    return "\n".join(lines)
