"""Pictures of semantic occupancy in the Occ3D colour map: a BEV map (the top-most non-free label of every
column) and one camera's view (voxels drawn as their projected boxes, nearest in front), prediction beside
ground truth. BEV orientation as the detection pictures: x forward = up, y left = left."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from visionpad.geometry.camera import scale_K
from visionpad.occupancy.classes import FREE, OCC3D_CLASSES, OCC3D_COLORS_RGB, OCC3D_VOXEL_M, occ3d_voxel_centres
from visionpad.io_utils import write_png
from visionpad.occupancy.model import predict_semantics

from ..detection.pictures import CAMERA_PICTURE_SCALE, FONT

BEV_PIXELS_PER_VOXEL = 3
BACKGROUND_BGR = (30, 30, 30)
MIN_VOXEL_DEPTH_M = 0.5      # voxels nearer the camera plane are not drawn


def _bgr(label: np.ndarray) -> np.ndarray:
    return OCC3D_COLORS_RGB[label][..., ::-1]


def top_labels(sem: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:  # [X, Y, Z] -> [X, Y], FREE if none
    """The label of the highest non-free voxel of every column (among ``mask`` voxels when given)."""
    occ = sem != FREE
    if mask is not None:
        occ = occ & mask
    Z = sem.shape[2]
    k = Z - 1 - np.argmax(occ[:, :, ::-1], axis=2)         # highest occupied layer
    top = np.take_along_axis(sem, k[..., None], 2)[..., 0]
    return np.where(occ.any(2), top, FREE)


def bev_image(sem: np.ndarray, mask: np.ndarray | None = None, title: str = "") -> np.ndarray:
    top = top_labels(sem, mask)
    img = _bgr(top).copy()
    img[top == FREE] = BACKGROUND_BGR
    img = img[::-1, ::-1]                                   # x up, y left
    img = cv2.resize(np.ascontiguousarray(img), None, fx=BEV_PIXELS_PER_VOXEL, fy=BEV_PIXELS_PER_VOXEL,
                     interpolation=cv2.INTER_NEAREST)
    c = (img.shape[1] // 2, img.shape[0] // 2)
    cv2.circle(img, c, 4, (255, 255, 255), -1)              # the ego (grid centre)
    band = np.zeros((22, img.shape[1], 3), np.uint8)
    cv2.putText(band, title, (4, 16), FONT, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([band, img], 0)


def legend(labels, width: int) -> np.ndarray:
    labels = [int(l) for l in labels if l != FREE]
    rows = max(1, -(-len(labels) // 4))
    img = np.zeros((rows * 20 + 4, width, 3), np.uint8)
    for i, l in enumerate(labels):
        x, y = 6 + (i % 4) * (width // 4), 6 + (i // 4) * 20
        cv2.rectangle(img, (x, y), (x + 12, y + 12), tuple(int(v) for v in _bgr(np.array(l))), -1)
        cv2.putText(img, OCC3D_CLASSES[l], (x + 16, y + 11), FONT, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def side_by_side(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, title: str) -> np.ndarray:
    """BGR: prediction | ground truth BEV (both over the camera-visible voxels), a legend below."""
    a = bev_image(pred, mask, f"prediction {title}")
    b = bev_image(gt, mask, "ground truth (camera-visible voxels)")
    top = np.concatenate([a, np.zeros((a.shape[0], 6, 3), np.uint8), b], 1)
    present = np.union1d(np.unique(pred[mask]), np.unique(gt[mask]))
    return np.concatenate([top, legend(present, top.shape[1])], 0)


def camera_view(image_rgb: np.ndarray, K: np.ndarray, T_cam_occ: np.ndarray, sem: np.ndarray, name: str,
                scale: int = CAMERA_PICTURE_SCALE) -> np.ndarray:
    """The occupied voxels of ``sem`` drawn over the image (enlarged ``scale`` times), far to near."""
    img = cv2.resize(np.ascontiguousarray(image_rgb[..., ::-1]), None, fx=scale, fy=scale,
                     interpolation=cv2.INTER_LINEAR)
    Ks = np.asarray(scale_K(np.asarray(K, np.float64), scale, scale))
    occ = sem != FREE
    ctr = occ3d_voxel_centres()[occ]                        # [P, 3]
    lab = sem[occ]
    pc = ctr @ T_cam_occ[:3, :3].T + T_cam_occ[:3, 3]
    keep = pc[:, 2] > MIN_VOXEL_DEPTH_M
    pc, lab = pc[keep], lab[keep]
    uv = (pc @ Ks.T)[:, :2] / pc[:, 2:3]
    r = 0.5 * OCC3D_VOXEL_M * Ks[0, 0] / pc[:, 2]           # half the voxel's projected width, pixels
    h, w = img.shape[:2]
    vis = (uv[:, 0] + r > 0) & (uv[:, 0] - r < w) & (uv[:, 1] + r > 0) & (uv[:, 1] - r < h)
    layer = img.copy()
    for i in np.nonzero(vis)[0][np.argsort(-pc[vis, 2])]:
        p0 = (int(uv[i, 0] - r[i]), int(uv[i, 1] - r[i]))
        p1 = (int(uv[i, 0] + r[i]), int(uv[i, 1] + r[i]))
        cv2.rectangle(layer, p0, p1, tuple(int(v) for v in _bgr(lab[i])), -1)
    img = cv2.addWeighted(layer, 0.6, img, 0.4, 0)
    band = np.zeros((22, w, 3), np.uint8)
    cv2.putText(band, name, (4, 16), FONT, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([band, img], 0)


def camera_side_by_side(image_rgb, K, T_cam_occ, pred, gt, channel: str) -> np.ndarray:
    a = camera_view(image_rgb, K, T_cam_occ, pred, f"{channel}: prediction")
    b = camera_view(image_rgb, K, T_cam_occ, gt, f"{channel}: ground truth (all voxels)")
    return np.concatenate([a, np.zeros((6, a.shape[1], 3), np.uint8), b], 0)


def write_training_preview(path, batch: dict, out: dict, model, centres: torch.Tensor) -> None:
    """Training preview: BEV of batch element 0, current prediction beside the ground truth."""
    pred, _ = predict_semantics(model, out["occ_features"][:1].detach(), batch["T_ref_occ"][:1], centres)
    gt = batch["occupancy"]["semantics"][0].cpu().numpy()
    mask = batch["occupancy"]["mask_camera"][0].cpu().numpy()
    write_png(path, side_by_side(pred, gt, mask, f"step {path.stem}"))
