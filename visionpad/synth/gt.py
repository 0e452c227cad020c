"""The synthetic world's extra ground truth, beside the nuScenes tables (``<dataroot>/visionpad_gt/``): one home
for its layout and its reader. Real nuScenes has none of it; evaluation uses it only when it exists.

* ``images/<sample_data token>.npz``: per camera image, exact depth, world velocity and object id per pixel;
* ``occupancy/<sample_token>.npz``: per key frame, a coarse label grid with per-voxel world velocity;
* ``README.json``: what each file holds and the options that wrote the world.
(Semantic occupancy is written in the Occ3D layout, ``<dataroot>/gts/``, which the toolkit reads as real data.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

GT_DIR = "visionpad_gt"


def gt_root(dataroot) -> Path:
    return Path(dataroot) / GT_DIR


def images_dir(dataroot) -> Path:
    return gt_root(dataroot) / "images"


def occupancy_velocity_path(dataroot, sample_token: str) -> Path:
    return gt_root(dataroot) / "occupancy" / f"{sample_token}.npz"


def readme_path(dataroot) -> Path:
    return gt_root(dataroot) / "README.json"


def sample_at(gt: np.ndarray, W: int, H: int) -> np.ndarray:
    """Nearest sample of a full-resolution map [h, w, ...] (depth, velocity) at the pixel centres of a W x H
    image (OpenCV convention)."""
    h0, w0 = gt.shape[:2]
    xs = np.clip(np.round((np.arange(W) + 0.5) * w0 / W - 0.5).astype(int), 0, w0 - 1)
    ys = np.clip(np.round((np.arange(H) + 0.5) * h0 / H - 0.5).astype(int), 0, h0 - 1)
    return gt[ys][:, xs]


def exact_depth_and_speed(path: Path, W: int, H: int):
    """The exact z depth [H, W] (metres, 0 = sky) and ground speed [H, W] (m/s) of one image at W x H."""
    z = np.load(path)
    speed = np.linalg.norm(sample_at(z["velocity"][..., :2].astype(np.float32), W, H), axis=-1)
    return sample_at(z["depth"], W, H), speed
