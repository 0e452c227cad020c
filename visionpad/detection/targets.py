"""CenterPoint-style BEV targets on the volume's (X, Y) grid, in the reference ego frame.

Cell (i, j) covers ``[min_x + i sx, min_x + (i+1) sx) x [min_y + j sy, ...)``. A box whose centre
falls in cell (i, j) is a positive of its class there; its heatmap is a Gaussian splat with the
CornerNet radius; its regression target at that cell is

  ``[dx, dy, z, log w, log l, log h, sin yaw, cos yaw, vx, vy]``  (``REG_FIELDS``)

with (dx, dy) in [0, 1) the centre's position inside the cell (in cells), z the box centre height
(m), yaw about the ego z axis (0 = heading +x), velocity in m/s (ego frame). Velocity entries of a
box without an annotated velocity (NaN, a single annotation) get weight 0.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from visionpad.detection.classes import CLASS_INDEX

REG_FIELDS = ("dx", "dy", "z", "log_w", "log_l", "log_h", "sin_yaw", "cos_yaw", "vx", "vy")
VEL_SLICE = slice(8, 10)
MIN_SIZE_M = 1e-3  # log-size targets of degenerate (zero-size) boxes stay finite


def gaussian_radius(length_cells: float, width_cells: float, min_overlap: float) -> float:
    """Largest radius (cells) by which a box's corners may move so that the moved box still has IoU >=
    ``min_overlap`` with the true one, taken over CornerNet's three cases (both corners inside, both
    outside, one of each), each a quadratic in the radius. Written as CenterNet/CenterPoint use it
    (including their ``(b + sqrt(disc)) / 2`` form, which is what their heatmaps were tuned with)."""
    h, w = length_cells, width_cells
    b1, c1 = h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(max(0.0, b1 ** 2 - 4 * c1))) / 2
    b2, c2 = 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 + math.sqrt(max(0.0, b2 ** 2 - 16 * c2))) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + math.sqrt(max(0.0, b3 ** 2 - 4 * a3 * c3))) / 2
    return min(r1, r2, r3)


def draw_gaussian(heat: np.ndarray, i: int, j: int, radius: int) -> None:
    """Max-splat ``exp(-(di^2 + dj^2) / (2 sigma^2))``, sigma = (2r + 1) / 6, into heat [X, Y] at (i, j)."""
    sigma = (2 * radius + 1) / 6.0
    d = np.arange(-radius, radius + 1)
    g = np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2 * sigma ** 2))
    X, Y = heat.shape
    i0, i1, j0, j1 = max(0, i - radius), min(X, i + radius + 1), max(0, j - radius), min(Y, j + radius + 1)
    np.maximum(heat[i0:i1, j0:j1], g[i0 - i + radius:i1 - i + radius, j0 - j + radius:j1 - j + radius],
               out=heat[i0:i1, j0:j1])


def bev_cell(grid_min, grid_max, grid_dims):
    """(sx, sy) cell size in metres."""
    return ((grid_max[0] - grid_min[0]) / grid_dims[0], (grid_max[1] - grid_min[1]) / grid_dims[1])


def box_targets(boxes: dict, grid_min, grid_max, grid_dims, min_overlap: float = 0.1, min_radius: int = 1):
    """Targets of one sample. ``boxes``: the dataset's reference-frame dict (``center [M,3]``,
    ``size_wlh [M,3]``, ``yaw [M]``, ``velocity [M,3]``, ``category`` list).

    Returns ``heatmap [n_cls, X, Y]``, ``reg [10, X, Y]``, ``reg_weight [10, X, Y]`` (1 at each positive's
    cell, velocity entries 0 when unknown), ``index [M', 3]`` (class, i, j of each box kept) float32/int64.
    Boxes of no detection class, without a LiDAR point (0 points: the devkit never scores those; mmdetection3d's
    ``use_valid_flag``; -1 = unknown, kept as the devkit keeps it) or with their centre outside the grid (x, y and
    z) are dropped. When two boxes share a cell, the later one's regression target is kept (both heatmap peaks stay)."""
    from visionpad.detection.classes import DETECTION_CLASSES, detection_name

    X, Y = int(grid_dims[0]), int(grid_dims[1])
    sx, sy = bev_cell(grid_min, grid_max, grid_dims)
    heat = np.zeros((len(DETECTION_CLASSES), X, Y), np.float32)
    reg = np.zeros((len(REG_FIELDS), X, Y), np.float32)
    wt = np.zeros((len(REG_FIELDS), X, Y), np.float32)
    kept = []
    for m, cat in enumerate(boxes["category"]):
        name = detection_name(cat)
        if name is None or ("num_lidar_pts" in boxes and boxes["num_lidar_pts"][m] == 0):  # -1: unknown, kept
            continue
        cx, cy, cz = (float(v) for v in boxes["center"][m])
        if not grid_min[2] <= cz < grid_max[2]:
            continue
        fx, fy = (cx - grid_min[0]) / sx, (cy - grid_min[1]) / sy
        i, j = math.floor(fx), math.floor(fy)
        if not (0 <= i < X and 0 <= j < Y):
            continue
        w, l, h = (max(MIN_SIZE_M, float(v)) for v in boxes["size_wlh"][m])
        r = max(min_radius, int(gaussian_radius(l / sx, w / sy, min_overlap)))
        c = CLASS_INDEX[name]
        draw_gaussian(heat[c], i, j, r)
        heat[c, i, j] = 1.0  # the peak is exactly 1 (the focal loss's positive)
        yaw = float(boxes["yaw"][m])
        vx, vy = (float(v) for v in boxes["velocity"][m][:2])
        reg[:, i, j] = [fx - i, fy - j, cz, math.log(w), math.log(l), math.log(h), math.sin(yaw), math.cos(yaw),
                        vx if math.isfinite(vx) else 0.0, vy if math.isfinite(vy) else 0.0]
        wt[:, i, j] = 1.0
        if not (math.isfinite(vx) and math.isfinite(vy)):
            wt[VEL_SLICE, i, j] = 0.0
        kept.append((c, i, j))
    return heat, reg, wt, np.array(kept, np.int64).reshape(-1, 3)


def batch_targets(boxes: list[dict], grid_min, grid_max, grid_dims, min_overlap: float, min_radius: int,
                  device="cpu") -> dict:
    """:func:`box_targets` of every sample of a batch, stacked: heatmap [B, n_cls, X, Y], reg and
    reg_weight [B, 10, X, Y] (torch, float32)."""
    per = [box_targets(b, grid_min, grid_max, grid_dims, min_overlap, min_radius) for b in boxes]
    stack = lambda k: torch.from_numpy(np.stack([p[k] for p in per])).to(device)
    return {"heatmap": stack(0), "reg": stack(1), "reg_weight": stack(2)}
