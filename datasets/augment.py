"""Train-time augmentation that keeps the geometry exact.

* Resize + crop (one scale and crop per sample, for current and adjacent frames alike):
  ``K' = M K`` with ``M = [[sx, 0, (sx-1)/2 - x0], [0, sy, (sy-1)/2 - y0], [0, 0, 1]]``
  (pixel-area resize in the OpenCV pixel-centre convention, then crop at (x0, y0)).
* BEV rotation/scaling as a change of the ego frame, ``A = [[s R_z(theta), 0], [0, 1]]``:
  ``T_ego_cam' = A T_ego_cam`` and ``T_global_ego' = T_global_ego A^-1`` for every image (current
  and adjacent), so global geometry and T_camadj_cam are unchanged and ego-frame points, boxes,
  the voxel grid and T_egoadj_ego' = A T_egoadj_ego A^-1 move together. With s != 1 the ego
  frame is a similarity frame (units of s metres).
* BEV flips (``bev_flip``, fine-tuning only): A also mirrors y (and, independently, x) with
  probability 1/2 each, BEVDet-style; images are untouched, so the world seen through the mirrored
  poses is the mirror image, and boxes mirror with it (yaw -> -yaw for y, pi - yaw for x).
* Boxes are returned in the *reference* ego frame, the (augmented) ego pose of the current frame's
  first camera (CAM_FRONT), the frame of the model's volume.
* Backbone masking: 32 px patches, ratio 0.3, returned as a mask; images (the supervision
  targets) are never modified.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from visionpad.geometry.poses import invert_rigid_np, quat_to_rotmat_np


@dataclass
class AugmentConfig:
    out_size: tuple[int, int] | None = None      # (W, H) after resize + crop; None = keep
    scale_range: tuple[float, float] = (1.0, 1.0)  # extra zoom on top of fitting out_size
    random_crop: bool = True                      # else centre crop
    bev_rot_deg: float = 0.0                      # uniform in [-deg, deg]
    bev_scale: tuple[float, float] = (1.0, 1.0)
    bev_flip: bool = False                        # mirror x and/or y, each with probability 1/2
    mask_ratio: float = 0.0                       # backbone-input masking (paper: 0.3)
    mask_patch: int = 32


def image_matrix(sx, sy, x0, y0) -> np.ndarray:
    return np.array([[sx, 0.0, (sx - 1) / 2 - x0], [0.0, sy, (sy - 1) / 2 - y0], [0.0, 0.0, 1.0]])


def bev_matrix(theta: float, s: float, flip_x: bool = False, flip_y: bool = False) -> np.ndarray:
    """A = diag(fx, fy, 1) s R_z(theta): rotate and scale, then mirror."""
    A = np.eye(4)
    c, si = np.cos(theta), np.sin(theta)
    A[:3, :3] = np.diag([-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0, 1.0]) @ (
        s * np.array([[c, -si, 0], [si, c, 0], [0, 0, 1.0]]))
    return A


def _resize_crop(frame, out_size, s_extra, fx, fy):
    W, H = out_size
    imgs, Ks = [], []
    for img, K in zip(frame["images"], frame["K"]):
        h0, w0 = img.shape[:2]
        s = max(W / w0, H / h0) * s_extra
        nw, nh = max(W, int(round(w0 * s))), max(H, int(round(h0 * s)))
        sx, sy = nw / w0, nh / h0
        x0, y0 = int(round(fx * (nw - W))), int(round(fy * (nh - H)))
        r = cv2.resize(np.ascontiguousarray(img), (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        imgs.append(r[y0:y0 + H, x0:x0 + W])
        Ks.append(image_matrix(sx, sy, x0, y0) @ K)
    frame["images"], frame["K"] = imgs, np.stack(Ks)


def _bev(frame, A):
    frame["T_ego_cam"] = A @ frame["T_ego_cam"]
    frame["T_global_ego"] = frame["T_global_ego"] @ invert_rigid_np(A)


def _mask(images, ratio, patch, rng):
    out = []
    for img in images:
        h, w = img.shape[:2]
        gh, gw = -(-h // patch), -(-w // patch)
        n = gh * gw
        m = np.ones(n, np.float32)
        m[rng.choice(n, int(round(ratio * n)), replace=False)] = 0
        out.append(np.kron(m.reshape(gh, gw), np.ones((patch, patch), np.float32))[:h, :w][None])
    return np.stack(out)


def _keyframe_extras(kf, A, T_global_ref):
    """LiDAR poses in the augmented ego frame; boxes in the reference frame ``T_global_ref`` (the
    augmented current CAM_FRONT ego pose: ego poses of the LIDAR_TOP sweep and of CAM_FRONT differ by
    the ~35 ms between their triggers)."""
    T_el = np.asarray(kf["lidar_T_ego_lidar"]).reshape(4, 4)
    T_ge = np.asarray(kf["lidar_T_global_ego"]).reshape(4, 4)
    kf["T_ego_lidar"] = A @ T_el
    kf["T_global_ego_lidar"] = T_ge @ invert_rigid_np(A)
    T_eg = invert_rigid_np(T_global_ref)
    n = len(kf["boxes"])
    centers = np.array([b["center"] for b in kf["boxes"]]).reshape(n, 3)
    R = np.stack([quat_to_rotmat_np(b["rotation_wxyz"]) for b in kf["boxes"]]) if n else np.zeros((0, 3, 3))
    vel = np.array([b["velocity"] for b in kf["boxes"]]).reshape(n, 3)
    R_e = T_eg[:3, :3] @ R
    s = np.cbrt(abs(np.linalg.det(A[:3, :3])))
    # yaw of the box's length axis (first column of R_e); under a mirror R_e is improper but its first
    # column is still the mirrored heading
    kf["boxes_ego"] = {
        "center": (centers @ T_eg[:3, :3].T + T_eg[:3, 3]).astype(np.float32),
        "size_wlh": (np.array([b["size_wlh"] for b in kf["boxes"]]).reshape(n, 3) * s).astype(np.float32),
        "yaw": np.arctan2(R_e[:, 1, 0], R_e[:, 0, 0]).astype(np.float32),
        "velocity": (vel @ T_eg[:3, :3].T).astype(np.float32),
        "category": [b["category"] for b in kf["boxes"]],
        "instance": [b["instance_token"] for b in kf["boxes"]],
        "num_lidar_pts": np.array([b["num_lidar_pts"] for b in kf["boxes"]], np.int64).reshape(n),
    }
    return kf


def apply_augment(cfg: AugmentConfig | None, cur, adj, kf, rng: np.random.Generator, history=None):
    """Augment one sample in place (numpy frames); returns (cur, adj, kf, backbone_mask or None). Historical input
    frames (``history``, a dict like ``adj``) get the same resize, crop and BEV change; the backbone mask is drawn for
    the current frame's images only."""
    history = history or {}
    A = np.eye(4)
    mask = None
    if cfg is not None:
        if cfg.out_size is not None:
            s_extra = rng.uniform(*cfg.scale_range)
            fx, fy = (rng.uniform(), rng.uniform()) if cfg.random_crop else (0.5, 0.5)
            for f in [cur, *adj.values(), *history.values()]:
                _resize_crop(f, cfg.out_size, s_extra, fx, fy)
        theta = np.deg2rad(rng.uniform(-cfg.bev_rot_deg, cfg.bev_rot_deg)) if cfg.bev_rot_deg else 0.0
        s = rng.uniform(*cfg.bev_scale) if cfg.bev_scale != (1.0, 1.0) else 1.0
        flip_x, flip_y = (bool(f) for f in rng.random(2) < 0.5) if cfg.bev_flip else (False, False)
        if theta or s != 1.0 or flip_x or flip_y:
            A = bev_matrix(theta, s, flip_x, flip_y)
            for f in [cur, *adj.values(), *history.values()]:
                _bev(f, A)
        if cfg.mask_ratio > 0:
            mask = _mask(cur["images"], cfg.mask_ratio, cfg.mask_patch, rng)
    if kf is not None:
        kf = _keyframe_extras(kf, A, cur["T_global_ego"][0])
    return cur, adj, kf, mask
