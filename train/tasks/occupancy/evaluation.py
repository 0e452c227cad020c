"""``visionpad evaluate --task occupancy``: predictions on every labelled key frame of a split, scored with the
Occ3D protocol (confusion matrix over ``mask_camera`` voxels, per-class IoU, mIoU over the 17 non-free
classes, geometry IoU), once over the whole Occ3D grid and once over the voxels inside the model's grid
(outside it the model has no features and predicts free). Plus BEV and camera pictures.
"""

from __future__ import annotations

import numpy as np
import torch

from visionpad.occupancy.classes import OCC3D_CLASSES, SEMANTIC_CLASSES, occ3d_voxel_centres
from visionpad.occupancy.metrics import OccupancyMetric
from visionpad.occupancy.model import predict_semantics

from ..evaluation import Scorer
from .pictures import camera_side_by_side, side_by_side


class OccupancyScorer(Scorer):
    """The Occ3D confusion matrices over ``mask_camera`` voxels: the whole Occ3D grid and inside the model's grid."""

    def __init__(self, model, cfg, ds, split, dataroot=None):
        super().__init__(model, cfg, ds, split, dataroot)
        self.centres = torch.from_numpy(occ3d_voxel_centres().reshape(-1, 3).astype(np.float32))
        self.whole, self.reach = OccupancyMetric(), OccupancyMetric()

    def add(self, batch):
        o = self.model(batch)
        self.pred, inside = predict_semantics(self.model, o["occ_features"], batch["T_ref_occ"], self.centres)
        gt = batch["occupancy"]["semantics"][0].numpy()
        mask = batch["occupancy"]["mask_camera"][0].numpy()
        self.whole.add(gt, self.pred, mask)
        self.reach.add(gt, self.pred, mask & inside)

    def picture(self, batch, folder):
        tok, pred = batch["sample_token"][0], self.pred
        gt, mask = batch["occupancy"]["semantics"][0].numpy(), batch["occupancy"]["mask_camera"][0].numpy()
        img, channel = self.first_camera(batch)
        # the first camera's ego pose is the reference frame: T_cam_occ = inv(T_ego_cam) @ T_ref_occ
        T_cam_occ = np.linalg.inv(batch["T_ego_cam"][0, 0].numpy().astype(np.float64)) @ \
            batch["T_ref_occ"][0].numpy().astype(np.float64)
        self.write_pictures(batch, folder, side_by_side(pred, gt, mask, f"{batch['scene_name'][0]} {tok[:8]}"),
                            camera_side_by_side(img, batch["K"][0, 0].numpy(), T_cam_occ, pred, gt, channel))

    def finish(self, out_dir, max_samples):
        return {"frames": self.whole.frames,
                "grid": {"model_min": list(self.cfg.grid_min), "model_max": list(self.cfg.grid_max)},
                "occ3d": self.whole.result(), "model_grid": self.reach.result()}

    def logged(self, res):
        return {k: {m: res[k][m] for m in ("miou", "geometry_iou")} for k in ("occ3d", "model_grid")}


def _fmt(v):
    return "absent" if v is None else f"{v:.4f}"


def format_occupancy(res: dict) -> str:
    lines = [f"frames {res['frames']}  split {res['split']}"]
    for key, label in (("occ3d", "Occ3D grid, mask_camera"), ("model_grid", "inside the model's grid, mask_camera")):
        m = res[key]
        lines.append(f"{label}: mIoU {_fmt(m['miou'])} (challenge script {_fmt(m['miou_occ3d_script'])})  "
                     f"geometry IoU {_fmt(m['geometry_iou'])}  voxels {m['voxels_scored']}")
        lines.append("  IoU per class: " + ", ".join(f"{OCC3D_CLASSES[c]} {_fmt(m['iou_per_class'][OCC3D_CLASSES[c]])}"
                                                     for c in SEMANTIC_CLASSES))
        if m["absent_classes"]:
            lines.append(f"  absent from the ground truth (not in mIoU): {', '.join(m['absent_classes'])}")
    return "\n".join(lines)
