"""Pictures of map segmentation: per class, prediction against ground truth over the BEV canvas (green both, red
predicted only, blue missed; the model's grid outlined), and one camera's view with the classes painted on the
ground plane, prediction above ground truth, each with a legend. BEV orientation as the other pictures: x forward =
up, y left = left."""

from __future__ import annotations

import cv2
import numpy as np

from visionpad.geometry.camera import scale_K
from visionpad.io_utils import write_png
from visionpad.map.canvas import Canvas
from visionpad.map.classes import MAP_CLASSES, MAP_COLOURS

from ..detection.pictures import CAMERA_PICTURE_SCALE, FONT

BEV_PIXELS_PER_CELL = 1
PICTURE_THRESHOLD = 0.5
BOTH_BGR, PRED_BGR, MISSED_BGR = (60, 200, 60), (60, 60, 230), (230, 120, 40)
BACKGROUND_BGR, OUTSIDE_BGR = (30, 30, 30), (18, 18, 18)
PANELS_PER_ROW = 4
# ground-plane paint order in camera pictures: areas first, lines over them
PAINT_ORDER = ("drivable_area", "walkway", "carpark_area", "ped_crossing", "stop_line", "divider", "ped_crossing_edge",
               "contour")


def _band(text: str, width: int, height: int = 20) -> np.ndarray:
    band = np.zeros((height, width, 3), np.uint8)
    cv2.putText(band, text, (4, height - 6), FONT, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return band


def class_panel(pred: np.ndarray, gt: np.ndarray, in_grid: np.ndarray, title: str) -> np.ndarray:
    """BGR [X+band, Y]: one class on the canvas (bool [X, Y] masks)."""
    img = np.empty((*pred.shape, 3), np.uint8)
    img[:] = BACKGROUND_BGR
    img[~in_grid] = OUTSIDE_BGR
    img[pred & gt] = BOTH_BGR
    img[pred & ~gt] = PRED_BGR
    img[~pred & gt] = MISSED_BGR
    ii, jj = np.nonzero(in_grid.any(1))[0], np.nonzero(in_grid.any(0))[0]
    img = np.ascontiguousarray(img[::-1, ::-1])                    # x up, y left
    X, Y = pred.shape
    if len(ii):
        cv2.rectangle(img, (Y - 1 - int(jj[-1]), X - 1 - int(ii[-1])), (Y - 1 - int(jj[0]), X - 1 - int(ii[0])),
                      (200, 200, 200), 1)
    cv2.circle(img, (Y // 2, X // 2), 2, (255, 255, 255), -1)        # the ego
    if BEV_PIXELS_PER_CELL > 1:
        img = cv2.resize(img, None, fx=BEV_PIXELS_PER_CELL, fy=BEV_PIXELS_PER_CELL, interpolation=cv2.INTER_NEAREST)
    return np.concatenate([_band(title, img.shape[1]), img], 0)


def bev_grid(prob: np.ndarray, gt: np.ndarray, in_grid: np.ndarray, title: str, classes=MAP_CLASSES,
             threshold: float = PICTURE_THRESHOLD) -> np.ndarray:
    """BGR: a panel per class (``prob`` [K, X, Y] probabilities, ``gt`` [K, X, Y]), the title and a legend."""
    panels = []
    for k, name in enumerate(classes):
        p, g = prob[k] >= threshold, gt[k].astype(bool)
        u = (p | g)[in_grid].sum()
        iou = f"IoU {(p & g)[in_grid].sum() / u:.2f} (grid)" if u else "absent"
        panels.append(class_panel(p, g, in_grid, f"{name}: {iou}"))
    h, w = panels[0].shape[:2]
    while len(panels) % PANELS_PER_ROW:
        panels.append(np.zeros((h, w, 3), np.uint8))
    gap = np.zeros((h, 4, 3), np.uint8)
    rows = [np.concatenate(sum(([p, gap] for p in panels[r:r + PANELS_PER_ROW]), [])[:-1], 1)
            for r in range(0, len(panels), PANELS_PER_ROW)]
    body = np.concatenate(rows, 0)
    legend = np.zeros((20, body.shape[1], 3), np.uint8)
    x = 4
    for colour, text in ((BOTH_BGR, "predicted and true"), (PRED_BGR, "predicted only"), (MISSED_BGR, "missed"),
                         ((200, 200, 200), f"outline: the model's grid; p >= {threshold:g}")):
        cv2.rectangle(legend, (x, 5), (x + 10, 15), colour, -1)
        cv2.putText(legend, text, (x + 14, 15), FONT, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        x += 30 + 8 * len(text)
    return np.concatenate([_band(title, body.shape[1]), body, legend], 0)


def ground_cells(K: np.ndarray, T_ref_cam: np.ndarray, w: int, h: int, canvas: Canvas):
    """(i [h, w], j [h, w], valid [h, w]): the canvas cell under each pixel's ray where it meets the ground (z = 0
    in the reference frame)."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ T_ref_cam[:3, :3].T
    o = T_ref_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(d[..., 2] < -1e-9, -o[2] / d[..., 2], np.nan)
    p = o[:2] + s[..., None] * d[..., :2]
    ij = np.floor(canvas.to_cells(p) + 0.5)
    X, Y = canvas.dims
    valid = np.isfinite(s) & (ij[..., 0] >= 0) & (ij[..., 0] < X) & (ij[..., 1] >= 0) & (ij[..., 1] < Y)
    ij = np.where(valid[..., None], ij, 0).astype(np.int64)
    return ij[..., 0], ij[..., 1], valid


def camera_view(image_rgb: np.ndarray, K: np.ndarray, T_ref_cam: np.ndarray, canvas: Canvas, masks: np.ndarray,
                title: str, classes=MAP_CLASSES, scale: int = CAMERA_PICTURE_SCALE) -> np.ndarray:
    """BGR: the image (enlarged ``scale`` times) with ``masks`` [K, X, Y] (bool) painted where rays meet the ground."""
    img = cv2.resize(np.ascontiguousarray(image_rgb[..., ::-1]), None, fx=scale, fy=scale,
                     interpolation=cv2.INTER_LINEAR)
    h, w = img.shape[:2]
    i, j, valid = ground_cells(np.asarray(scale_K(np.asarray(K, np.float64), scale, scale)), T_ref_cam, w, h, canvas)
    layer = img.copy()
    for name in PAINT_ORDER:
        k = classes.index(name)
        hit = valid & masks[k][i, j]
        layer[hit] = MAP_COLOURS[name][::-1]
    img = cv2.addWeighted(layer, 0.55, img, 0.45, 0)
    return np.concatenate([_band(title, w, 22), img], 0)


LEGEND_ENTRY_PX = 150  # width of one legend entry


def camera_legend(width: int, classes=MAP_CLASSES) -> np.ndarray:
    cols = max(1, min(4, width // LEGEND_ENTRY_PX))
    rows = -(-len(classes) // cols)
    img = np.zeros((rows * 20 + 4, width, 3), np.uint8)
    for n, name in enumerate(classes):
        x, y = 6 + (n % cols) * (width // cols), 6 + (n // cols) * 20
        cv2.rectangle(img, (x, y), (x + 12, y + 12), MAP_COLOURS[name][::-1], -1)
        cv2.putText(img, name, (x + 16, y + 11), FONT, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def camera_pair(image_rgb, K, T_ref_cam, canvas, prob, gt, channel: str, threshold: float = PICTURE_THRESHOLD):
    a = camera_view(image_rgb, K, T_ref_cam, canvas, prob >= threshold, f"{channel}: prediction (p >= {threshold:g})")
    b = camera_view(image_rgb, K, T_ref_cam, canvas, gt.astype(bool), f"{channel}: ground truth")
    return np.concatenate([a, np.zeros((6, a.shape[1], 3), np.uint8), b, camera_legend(a.shape[1])], 0)


def write_training_preview(path, batch: dict, out: dict, canvas: Canvas) -> None:
    """Training preview: the BEV panels of batch element 0 (current prediction against the ground truth)."""
    prob = out["map_logits"][0].detach().float().sigmoid().cpu().numpy()
    m = batch["map"]
    write_png(path, bev_grid(prob, m["masks"][0].cpu().numpy(), m["in_grid"][0].cpu().numpy(),
                             f"step {path.stem}"))
