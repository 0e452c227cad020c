"""Occupancy fine-tuning: the encoder + the per-voxel Occ3D head (``model.occupancy_head``), trained on the Occ3D
labels of the labelled key frames.

Trained voxels: the camera-visible ones (``mask_camera``, the voxels the Occ3D metric counts) whose
centre lies inside the model's grid. Loss: cross-entropy with ENet class weights from the labelled
scenes' class counts (``occ_class_weights``), plus ``w_occ_lovasz`` x Lovász-softmax.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from visionpad.losses.occupancy import enet_class_weights, occupancy_losses
from visionpad.model.occupancy import OccupancyModel, occ_points_in_ref
from visionpad.occupancy.classes import OCC3D_CLASSES, occ3d_voxel_centres

from ...datasets import Occupancy
from ..occupancy_pictures import write_training_preview
from .base import FinetuneTask

logger = logging.getLogger(__name__)


def trained_voxels(model: OccupancyModel, batch: dict, centres: torch.Tensor):
    """Per sample: (points [P, 3] reference frame, labels [P] long) of the camera-visible voxels inside the grid."""
    out = []
    for b in range(batch["T_ref_occ"].shape[0]):
        pts = occ_points_in_ref(batch["T_ref_occ"][b:b + 1], centres)[0]
        sel = batch["occupancy"]["mask_camera"][b].reshape(-1) & model.occ_head.inside(pts)
        out.append((pts[sel], batch["occupancy"]["semantics"][b].reshape(-1)[sel].long()))
    return out


class OccupancyTask(FinetuneTask):
    name = "occupancy"
    progress_keys = ("total", "ce", "lovasz")
    fields = (Occupancy(),)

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
        write_training_preview(path, batch, outputs, self.model, self.centres)
