"""Evaluation metrics as pure functions (numpy): depth (Eigen et al.), image, velocity end-point error."""

from __future__ import annotations

import numpy as np

DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def depth_errors(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Standard depth metrics over valid pixels (both arrays already capped and > 0)."""
    thresh = np.maximum(gt / pred, pred / gt)
    return {"abs_rel": float(np.mean(np.abs(gt - pred) / gt)), "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
            "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
            "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
            "a1": float(np.mean(thresh < 1.25)), "a2": float(np.mean(thresh < 1.25 ** 2)),
            "a3": float(np.mean(thresh < 1.25 ** 3))}


class DepthAccumulator:
    """Per-image metrics averaged over images, metric and median-scaled (Monodepth2 protocol)."""

    def __init__(self, min_depth: float, max_depth: float):
        self.min, self.max = min_depth, max_depth
        self.metric, self.median, self.pixels = [], [], 0

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        m = (gt > self.min) & (gt < self.max) & np.isfinite(pred)
        if m.sum() < 5:
            return
        p, g = np.clip(pred[m], self.min, self.max), gt[m]
        self.metric.append(depth_errors(p, g))
        ratio = np.median(g) / max(np.median(p), 1e-6)
        self.median.append(depth_errors(np.clip(p * ratio, self.min, self.max), g))
        self.pixels += int(m.sum())

    def result(self) -> dict:
        avg = lambda rows: {k: float(np.mean([r[k] for r in rows])) for k in DEPTH_KEYS} if rows else {}
        return {"metric": avg(self.metric), "median_scaled": avg(self.median), "images": len(self.metric),
                "pixels": self.pixels, "range_m": [self.min, self.max]}


def psnr(pred: np.ndarray, target: np.ndarray) -> float:
    mse = float(np.mean((pred - target) ** 2))
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def points_in_box(points: np.ndarray, center: np.ndarray, size_wlh: np.ndarray, yaw: float) -> np.ndarray:
    """Boolean mask of points [M, 3] inside a yaw-rotated box (nuScenes size order w, l, h)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = points - center
    x = c * d[:, 0] + s * d[:, 1]
    y = -s * d[:, 0] + c * d[:, 1]
    w, l, h = size_wlh
    return (np.abs(x) <= l / 2) & (np.abs(y) <= w / 2) & (np.abs(d[:, 2]) <= h / 2)
