"""Occupancy fine-tuning: the encoder + the per-voxel Occ3D head (``visionpad.occupancy.head``), trained on the Occ3D
labels of the labelled key frames.

Trained voxels: the camera-visible ones (``mask_camera``, the voxels the Occ3D metric counts) whose
centre lies inside the model's grid. Loss: cross-entropy with ENet class weights from the labelled
scenes' class counts (``occ_class_weights``), plus ``w_occ_lovasz`` x Lovász-softmax.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from visionpad.occupancy.classes import OCC3D_CLASSES, occ3d_voxel_centres
from visionpad.occupancy.loss import enet_class_weights, occupancy_losses
from visionpad.occupancy.model import OccupancyModel, occ_points_in_ref

from ....datasets import Occupancy
from ..base import FinetuneTask, Validator
from .evaluation import OccupancyScorer, format_occupancy

logger = logging.getLogger(__name__)


def trained_voxels(model: OccupancyModel, batch: dict, centres: torch.Tensor):
    """Per sample: (points [P, 3] reference frame, labels [P] long) of the camera-visible voxels inside the grid."""
    out = []
    for b in range(batch["T_ref_occ"].shape[0]):
        pts = occ_points_in_ref(batch["T_ref_occ"][b:b + 1], centres)[0]
        sel = batch["occupancy"]["mask_camera"][b].reshape(-1) & model.occ_head.inside(pts)
        out.append((pts[sel], batch["occupancy"]["semantics"][b].reshape(-1)[sel].long()))
    return out


def occupancy_model(cfg) -> OccupancyModel:
    from ...build import encoder_spec

    return OccupancyModel(encoder_spec(cfg), cfg.occ_hidden)


class OccupancyTask(FinetuneTask):
    name = "occupancy"
    summary = "semantic occupancy in the Occ3D-nuScenes format, scored by the Occ3D protocol (mIoU)"
    progress_keys = ("total", "ce", "lovasz")
    fields = (Occupancy(),)
    # Occ3D mIoU over the camera-visible voxels inside the model's grid
    validator = Validator("val_miou_grid", True, None)
    scorer = OccupancyScorer
    format_result = staticmethod(format_occupancy)
    title, tag = "semantic occupancy (Occ3D format)", "occ"
    result_keys = (("model_grid", "camera-visible voxels inside the model's grid (it cannot see farther)"),
             ("occ3d", "camera-visible voxels of the whole Occ3D grid (outside the model's grid: free)"))
    headline = ("mIoU", "IoU_geo")
    converged_tol = 0.01
    class_table = "iou_per_class"

    @classmethod
    def model(cls, cfg):
        return occupancy_model(cfg)

    @classmethod
    def evaluation_errors(cls):
        from visionpad.occupancy.labels import OccLabelError

        return (OccLabelError,)

    def setup(self, cfg, model, dataset, device):
        super().setup(cfg, model, dataset, device)
        self.weights = None
        if cfg.occ_class_weights == "enet":
            w = enet_class_weights(dataset.occ_class_counts)
            logger.info("class weights (ENet, %d labelled key frames): %s", dataset.num_samples,
                        ", ".join(f"{n} {x:.2f}" for n, x in zip(OCC3D_CLASSES, w)))
            self.weights = torch.from_numpy(w).to(device)
        self.centres = torch.from_numpy(occ3d_voxel_centres().reshape(-1, 3).astype(np.float32)).to(device)

    def losses(self, net, batch):
        o = net(batch)
        logits, labels = [], []
        for b, (pts, lab) in enumerate(trained_voxels(self.model, batch, self.centres)):
            logits.append(self.model.occ_head.classify_points(o["occ_features"][b:b + 1], pts[None])[0])
            labels.append(lab)
        cfg = self.cfg
        return occupancy_losses(torch.cat(logits), torch.cat(labels), self.weights, cfg.w_occ_ce, cfg.w_occ_lovasz), o

    def preview(self, path, batch, outputs):
        from .pictures import write_training_preview

        write_training_preview(path, batch, outputs, self.model, self.centres)

    @classmethod
    def validation_scores(cls, checkpoint, shards, split, max_samples, out_dir):
        r = cls.evaluate(checkpoint, shards, split, out_dir, max_samples, pictures=0)
        return {"val_miou_grid": r["model_grid"]["miou"], "val_miou": r["occ3d"]["miou"],
                "val_geometry_iou_grid": r["model_grid"]["geometry_iou"]}

    @staticmethod
    def frames_of(m):
        return len(m.get("frame_records", []))

    @staticmethod
    def resampled(m, weights):
        from visionpad.occupancy.metrics import weighted_scores

        if "frame_records" not in m:
            return {}
        s = weighted_scores(m["frame_records"], weights)
        return {"mIoU": s["miou"], "IoU_geo": s["geometry_iou"]}

    @staticmethod
    def table_columns(m):
        return {"mIoU": m["miou"], "IoU_geo": m["geometry_iou"], "IoU_free": m["free_iou"]}


# the evaluation of ``visionpad evaluate --task occupancy`` (``FinetuneTask.evaluate``)
evaluate_occupancy = OccupancyTask.evaluate
