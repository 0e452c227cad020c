"""The downstream occupancy model: the pre-training encoder (same parameter names) + a per-voxel head."""

from __future__ import annotations

import numpy as np
import torch

from visionpad.model.encoder import EncoderSpec, VolumeEncoder
from visionpad.occupancy.head import OccupancyHead
from visionpad.occupancy.classes import FREE, OCC3D_DIMS

PREDICT_CHUNK = 131072  # voxels classified per call (memory: chunk x hidden floats)


def occ_points_in_ref(T_ref_occ: torch.Tensor,   # [B, 4, 4]
                      centres: torch.Tensor) -> torch.Tensor:  # [P, 3] Occ3D-grid frame -> [B, P, 3] reference frame
    T = T_ref_occ.to(centres.dtype)
    return torch.einsum("bij,pj->bpi", T[:, :3, :3], centres) + T[:, None, :3, 3]


class OccupancyModel(VolumeEncoder):
    def __init__(self, encoder: EncoderSpec, hidden: int = 32):
        super().__init__(encoder)  # the encoder first: at one seed it starts as VisionPAD's does
        e = encoder
        self.occ_head = OccupancyHead(e.voxel_channels, hidden, e.grid_min, e.grid_max, e.grid_dims)

    def forward(self, batch: dict) -> dict:
        volume, _ = self.encode_batch(batch)
        return {"volume": volume, "occ_features": self.occ_head.features(volume)}


@torch.no_grad()
def predict_semantics(model: OccupancyModel, feats: torch.Tensor,   # [1, hidden, X, Y, Z]
                      T_ref_occ: torch.Tensor,                        # [1, 4, 4]
                      centres: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:  # [P, 3] Occ3D grid frame
    """(labels uint8 [200, 200, 16], inside bool [200, 200, 16]): the argmax class of every Occ3D voxel whose
    centre lies inside the model's grid, free elsewhere."""
    pts = occ_points_in_ref(T_ref_occ, centres)[0]
    inside = model.occ_head.inside(pts)
    pred = torch.full((len(pts),), FREE, dtype=torch.uint8)
    idx = torch.nonzero(inside)[:, 0]
    for a in range(0, len(idx), PREDICT_CHUNK):
        i = idx[a:a + PREDICT_CHUNK]
        logits = model.occ_head.classify_points(feats, pts[i][None])[0]
        pred[i.cpu()] = logits.argmax(-1).to(torch.uint8).cpu()
    return pred.reshape(OCC3D_DIMS).numpy(), inside.reshape(OCC3D_DIMS).cpu().numpy()
