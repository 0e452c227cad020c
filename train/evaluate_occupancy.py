"""``visionpad evaluate --task occupancy``: predictions on every labelled key frame of a split, scored with the
Occ3D protocol (confusion matrix over ``mask_camera`` voxels, per-class IoU, mIoU over the 17 non-free
classes, geometry IoU), once over the whole Occ3D grid and once over the voxels inside the model's grid
(outside it the model has no features and predicts free). Plus BEV and camera pictures.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from visionpad.io_utils import atomic_write_json, write_png
from visionpad.model.occupancy import predict_semantics
from visionpad.occupancy.classes import OCC3D_CLASSES, SEMANTIC_CLASSES, occ3d_voxel_centres
from visionpad.occupancy.metrics import OccupancyMetric
from visionpad.shards.splits import default_splits

from ..datasets import StreamingLoader
from . import build
from .init import load_trained
from .occupancy_pictures import camera_side_by_side, side_by_side
from .run_folder import trained_scenes_scored
from .tensorboard_log import log_evaluation
from .tasks import OccupancyTask

logger = logging.getLogger(__name__)


def load_occupancy_model(checkpoint, device="cpu"):
    return load_trained(checkpoint, "occupancy", device)


@torch.no_grad()
def evaluate_occupancy(checkpoint, shards: str, split: str | None = None, out_dir=None, max_samples=None,
                       pictures: int = 4, progress=None) -> dict:
    """Score every labelled key frame of ``split`` (default: the version's val split); writes OUT/metrics.json
    and OUT/pictures/*.png (OUT defaults to RUN/eval_occupancy_<split>)."""
    model, cfg = load_occupancy_model(checkpoint)
    split = split or default_splits(shards)[1]
    if split is None:
        raise ValueError(f"{shards}: no default evaluation split for this nuScenes version; pass --split")
    out_dir = Path(out_dir or Path(checkpoint).resolve().parent.parent / f"eval_occupancy_{split}")
    ds = build.dataset(cfg, shards, "evaluate", fields=OccupancyTask.fields, split=split)
    trained_scenes_scored(checkpoint, ds.scene_names)
    centres = torch.from_numpy(occ3d_voxel_centres().reshape(-1, 3).astype(np.float32))
    whole, reach = OccupancyMetric(), OccupancyMetric()
    for n, batch in enumerate(StreamingLoader(ds)):
        o = model(batch)
        pred, inside = predict_semantics(model, o["occ_features"], batch["T_ref_occ"], centres)
        gt = batch["occupancy"]["semantics"][0].numpy()
        mask = batch["occupancy"]["mask_camera"][0].numpy()
        whole.add(gt, pred, mask)
        reach.add(gt, pred, mask & inside)
        if n < pictures:
            tok = batch["sample_token"][0]
            write_png(out_dir / "pictures" / f"{tok}_bev.png",
                      side_by_side(pred, gt, mask, f"{batch['scene_name'][0]} {tok[:8]}"))
            img = (batch["images"][0, 0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            # the first camera's ego pose is the reference frame: T_cam_occ = inv(T_ego_cam) @ T_ref_occ
            T_cam_occ = np.linalg.inv(batch["T_ego_cam"][0, 0].numpy().astype(np.float64)) @ \
                batch["T_ref_occ"][0].numpy().astype(np.float64)
            write_png(out_dir / "pictures" / f"{tok}_{ds.channels[0]}.png",
                      camera_side_by_side(img, batch["K"][0, 0].numpy(), T_cam_occ, pred, gt, ds.channels[0]))
        if progress:
            progress()
        if max_samples and n + 1 >= max_samples:
            break
    res = {"checkpoint": str(checkpoint), "shards": shards, "split": split, "frames": whole.frames,
           "grid": {"model_min": list(cfg.grid_min), "model_max": list(cfg.grid_max)},
           "occ3d": whole.result(), "model_grid": reach.result()}
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / "metrics.json", res)
    log_evaluation(checkpoint, {k: {m: res[k][m] for m in ("miou", "geometry_iou")} for k in ("occ3d", "model_grid")},
                   f"eval/occupancy/{split}/")
    return res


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
