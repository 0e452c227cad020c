"""``visionpad evaluate --task map``: predictions on every mapped key frame of a split, scored with the BEVFusion
protocol (IoU per class at thresholds 0.35-0.65 and the best of them, mean over classes) and the UniAD protocol
(lanes IoU: the union of the thing classes at 0.5; drivable IoU; each thing class), once over the whole canvas and
once over the cells inside the model's grid (outside it the model has no features and predicts nothing). Plus BEV
and camera pictures. See ``visionpad.map.metrics``."""

from __future__ import annotations

import numpy as np

from visionpad.map.canvas import parse_canvas
from visionpad.map.classes import BEVFUSION_CLASSES, MAP_CLASSES, UNIAD_THINGS
from visionpad.map.metrics import BevfusionIoU, UniadIoU

from ..evaluation import Scorer
from .pictures import bev_grid, camera_pair

BEV_IDX = [MAP_CLASSES.index(c) for c in BEVFUSION_CLASSES]
THING_IDX = [MAP_CLASSES.index(c) for c in UNIAD_THINGS]
DRIVABLE = MAP_CLASSES.index("drivable_area")
# the parts of the canvas scored: (result key, what it covers)
REGIONS = (("whole_canvas", "every cell of the canvas"), ("model_grid", "the cells inside the model's grid"))


class MapScorer(Scorer):
    """BEVFusion's and UniAD's IoU accumulators, over the whole canvas and inside the model's grid."""

    def __init__(self, model, cfg, ds, split, dataroot=None):
        super().__init__(model, cfg, ds, split, dataroot)
        self.canvas = parse_canvas(cfg.map_canvas)
        self.bev = {r: BevfusionIoU() for r, _ in REGIONS}
        self.uni = {r: UniadIoU() for r, _ in REGIONS}

    def add(self, batch):
        self.prob = prob = self.model(batch)["map_logits"][0].float().sigmoid().numpy()
        m = batch["map"]
        gt, things, in_grid = m["masks"][0].numpy(), m["uniad_things"][0].numpy(), m["in_grid"][0].numpy()
        for region, valid in (("whole_canvas", None), ("model_grid", in_grid)):
            self.bev[region].add(prob[BEV_IDX], gt[BEV_IDX], valid)
            self.uni[region].add(prob[THING_IDX], prob[DRIVABLE], things, gt[DRIVABLE], valid)

    def picture(self, batch, folder):
        tok, prob = batch["sample_token"][0], self.prob
        gt, in_grid = batch["map"]["masks"][0].numpy(), batch["map"]["in_grid"][0].numpy()
        img, channel = self.first_camera(batch)
        T_ref_cam = batch["T_ego_cam"][0, 0].numpy().astype(np.float64)  # the first camera's ego pose is the ref
        self.write_pictures(batch, folder,
                            bev_grid(prob, gt, in_grid, f"{batch['scene_name'][0]} {tok[:8]}: prediction vs ground truth"),
                            camera_pair(img, batch["K"][0, 0].numpy(), T_ref_cam, self.canvas, prob, gt, channel))

    def finish(self, out_dir, max_samples):
        c, cfg = self.canvas, self.cfg
        return {"frames": self.bev["whole_canvas"].frames,
                "canvas": {"name": cfg.map_canvas, "x": [c.x_min, c.x_max], "y": [c.y_min, c.y_max],
                           "cell_m": c.cell, "dims": list(c.dims)},
                "grid": {"model_min": list(cfg.grid_min), "model_max": list(cfg.grid_max)},
                **{r: {"bevfusion": self.bev[r].result(), "uniad": self.uni[r].result()} for r, _ in REGIONS}}

    def logged(self, res):
        return {r: {"miou": res[r]["bevfusion"]["miou"], "lanes_iou": res[r]["uniad"]["iou"]["lanes"]}
                for r, _ in REGIONS}


def _fmt(v):
    return "absent" if v is None else f"{v:.4f}"


def format_map(res: dict) -> str:
    c = res["canvas"]
    lines = [f"frames {res['frames']}  split {res['split']}  canvas {c['name']} ({c['dims'][0]}x{c['dims'][1]}, "
             f"{c['cell_m']} m)"]
    for region, label in REGIONS:
        b, u = res[region]["bevfusion"], res[region]["uniad"]
        lines.append(f"{label}: BEVFusion mIoU {_fmt(b['miou'])} (the public script's mean {_fmt(b['miou_bevfusion_script'])})"
                     f"  UniAD lanes IoU {_fmt(u['iou']['lanes'])}  drivable IoU {_fmt(u['iou']['drivable'])}")
        lines.append("  BEVFusion IoU@max per class: " + ", ".join(f"{k} {_fmt(v)}" for k, v in b["iou_per_class"].items()))
        lines.append("  UniAD IoU per thing class: " + ", ".join(f"{k} {_fmt(u['iou'][k])}" for k in UNIAD_THINGS))
        absent = sorted(set(b["absent_classes"]) | set(u["absent_classes"]))
        if absent:
            lines.append(f"  absent from the ground truth (not averaged): {', '.join(absent)}")
    return "\n".join(lines)
