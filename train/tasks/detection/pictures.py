"""Pictures a person can check detections with: a BEV map of ground-truth and predicted boxes, and a
camera image with the predicted boxes projected. Everything in the reference ego frame (x forward =
up in the BEV picture, y left = left)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from visionpad.io_utils import write_png

from visionpad.detection.classes import CLASS_COLORS_BGR, DETECTION_CLASSES, detection_name
from visionpad.geometry.poses import invert_rigid_np

PIXELS_PER_M = 8
CAMERA_PICTURE_SCALE = 4     # camera pictures are drawn at 4x the stored image (cpu-tiny worlds are 160x90)
PICTURE_MIN_SCORE = 0.3      # predictions drawn (every prediction counts in the metrics)
MIN_PROJECT_DEPTH_M = 0.2    # box corners closer to the camera plane are not projected
FONT = cv2.FONT_HERSHEY_SIMPLEX


def box_corners(center, size_wlh, yaw) -> np.ndarray:
    """[8, 3] corners: bottom face then top face, the first two at the front (+length)."""
    w, l, h = size_wlh
    x = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * l / 2
    y = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    z = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * h / 2
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * x - s * y, s * x + c * y, z], 1) + np.asarray(center, float)


def _np_boxes(det: dict) -> dict:
    return {k: (v.detach().float().cpu().numpy() if isinstance(v, torch.Tensor) else v) for k, v in det.items()}


def gt_as_detections(boxes: dict) -> dict:
    """The dataset's reference-frame boxes as the decoder's fields (class index label, score 1); boxes of
    no detection class or without a LiDAR point (never scored) are left out."""
    names = [detection_name(c) for c in boxes["category"]]
    pts = boxes.get("num_lidar_pts", np.ones(len(names), int))
    keep = [i for i, n in enumerate(names) if n is not None and pts[i] != 0]  # -1 points: unknown
    return {"score": np.ones(len(keep)), "label": np.array([DETECTION_CLASSES.index(names[i]) for i in keep], int),
            "center": np.asarray(boxes["center"], float).reshape(-1, 3)[keep],
            "size_wlh": np.asarray(boxes["size_wlh"], float).reshape(-1, 3)[keep],
            "yaw": np.asarray(boxes["yaw"], float).reshape(-1)[keep]}


def bev_picture(gt: dict, pred: dict, grid_min, grid_max, title: str = "") -> np.ndarray:
    """BGR [H, W, 3]: ground truth thin, predictions (score >= PICTURE_MIN_SCORE) thick with a heading
    mark and score; grid lines every 10 m; a legend of the classes drawn."""
    gt, pred = _np_boxes(gt), _np_boxes(pred)
    ppm = PIXELS_PER_M
    Hp, Wp = int((grid_max[0] - grid_min[0]) * ppm), int((grid_max[1] - grid_min[1]) * ppm)
    img = np.full((Hp, Wp, 3), 30, np.uint8)
    to_px = lambda xy: np.stack([(grid_max[1] - xy[:, 1]) * ppm, (grid_max[0] - xy[:, 0]) * ppm], 1)
    for v in np.arange(np.ceil(grid_min[0] / 10) * 10, grid_max[0], 10):
        r = int((grid_max[0] - v) * ppm)
        cv2.line(img, (0, r), (Wp, r), (60, 60, 60), 1)
    for v in np.arange(np.ceil(grid_min[1] / 10) * 10, grid_max[1], 10):
        c = int((grid_max[1] - v) * ppm)
        cv2.line(img, (c, 0), (c, Hp), (60, 60, 60), 1)
    ego = to_px(np.array([[0.0, 0.0]]))[0].astype(int)
    cv2.drawMarker(img, tuple(ego), (255, 255, 255), cv2.MARKER_TRIANGLE_UP, 10, 2)
    drawn = set()
    for boxes, thick, is_pred in ((gt, 1, False), (pred, 2, True)):
        for k in range(len(boxes["score"])):
            if is_pred and boxes["score"][k] < PICTURE_MIN_SCORE:
                continue
            name = DETECTION_CLASSES[int(boxes["label"][k])]
            drawn.add(name)
            col = CLASS_COLORS_BGR[name] if is_pred else tuple(int(0.6 * c) + 60 for c in CLASS_COLORS_BGR[name])
            cr = box_corners(boxes["center"][k], boxes["size_wlh"][k], boxes["yaw"][k])[:4, :2]
            px = np.round(to_px(cr)).astype(np.int32)
            cv2.polylines(img, [px], True, col, thick, cv2.LINE_AA)
            if is_pred:
                front = px[:2].mean(0).astype(int)
                centre = np.round(to_px(np.asarray(boxes["center"][k][None, :2]))[0]).astype(int)
                cv2.line(img, tuple(centre), tuple(front), col, 1, cv2.LINE_AA)
    names = [n for n in DETECTION_CLASSES if n in drawn]
    widths = [cv2.getTextSize(n, FONT, 0.38, 1)[0][0] + 10 for n in names]
    rows, x = [[]], 4
    for n, w in zip(names, widths):  # the legend wraps to the picture's width
        if x + w > Wp and rows[-1]:
            rows.append([])
            x = 4
        rows[-1].append((n, x))
        x += w
    band = np.zeros((24 + 16 * len(rows), Wp, 3), np.uint8)
    cv2.putText(band, title or "BEV: ground truth thin, predictions thick (heading mark)", (4, 16), FONT, 0.38,
                (255, 255, 255), 1, cv2.LINE_AA)
    for r, row in enumerate(rows):
        for n, x in row:
            cv2.putText(band, n, (x, 34 + 16 * r), FONT, 0.38, CLASS_COLORS_BGR[n], 1, cv2.LINE_AA)
    return np.concatenate([band, img], 0)


def camera_picture(image_rgb: np.ndarray, K: np.ndarray, T_ref_cam: np.ndarray, pred: dict, name: str,
                   gt: dict | None = None, scale: int = CAMERA_PICTURE_SCALE) -> np.ndarray:
    """One camera image (RGB [H, W, 3] uint8, OpenCV K) enlarged ``scale`` times, with the predicted boxes'
    edges (score >= PICTURE_MIN_SCORE, class colours) and, if given, the ground truth (thin, grey) projected."""
    from visionpad.geometry.camera import scale_K

    img = cv2.resize(np.ascontiguousarray(image_rgb[..., ::-1]), None, fx=scale, fy=scale,
                     interpolation=cv2.INTER_LINEAR)
    Ks = np.asarray(scale_K(np.asarray(K, np.float64), scale, scale))
    T_cam_ref = invert_rigid_np(np.asarray(T_ref_cam, np.float64))
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    for boxes, is_pred in ((gt, False), (pred, True)):
        if boxes is None:
            continue
        boxes = _np_boxes(boxes)
        for k in range(len(boxes["score"])):
            if boxes["score"][k] < PICTURE_MIN_SCORE:
                continue
            c = box_corners(boxes["center"][k], boxes["size_wlh"][k], boxes["yaw"][k]) @ T_cam_ref[:3, :3].T + T_cam_ref[:3, 3]
            if (c[:, 2] < MIN_PROJECT_DEPTH_M).any():
                continue
            uv = (c @ Ks.T)[:, :2] / c[:, 2:3]
            col = CLASS_COLORS_BGR[DETECTION_CLASSES[int(boxes["label"][k])]] if is_pred else (170, 170, 170)
            for a, b in edges:
                cv2.line(img, tuple(np.round(uv[a]).astype(int)), tuple(np.round(uv[b]).astype(int)), col,
                         2 if is_pred else 1, cv2.LINE_AA)
    band = np.zeros((24, img.shape[1], 3), np.uint8)
    cv2.putText(band, f"{name}: predictions (score >= {PICTURE_MIN_SCORE}) in class colours, ground truth grey",
                (4, 17), FONT, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([band, img], 0)


def heatmap_picture(heatmap_logits: torch.Tensor, size: int) -> np.ndarray:  # [n_cls, X, Y] -> BGR [size, size]
    h = heatmap_logits.detach().float().sigmoid().amax(0).cpu().numpy()
    img = cv2.applyColorMap((h.clip(0, 1) * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    img = cv2.resize(img[::-1, ::-1].copy(), (size, size), interpolation=cv2.INTER_NEAREST)  # x up, y left
    band = np.zeros((44, size, 3), np.uint8)
    cv2.putText(band, "heatmap: max over classes (0 black, 1 yellow)", (4, 16), FONT, 0.42, (255, 255, 255), 1,
                cv2.LINE_AA)
    return np.concatenate([band, img], 0)


def write_training_preview(path: Path, batch: dict, out: dict, head, cfg) -> None:
    """Training preview: BEV of batch element 0 (ground truth and current predictions) beside its heatmap."""
    pred = head.decode({"heatmap": out["heatmap"][:1].detach(), "reg": out["reg"][:1].detach()})[0]
    bev = bev_picture(gt_as_detections(batch["boxes"][0]), pred, cfg.grid_min, cfg.grid_max)
    hm = heatmap_picture(out["heatmap"][0], bev.shape[1])
    hm = cv2.resize(hm, (bev.shape[1], bev.shape[0]), interpolation=cv2.INTER_NEAREST)
    write_png(path, np.concatenate([bev, hm], 1))
