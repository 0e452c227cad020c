"""Pinhole intrinsics helpers. The pixel-centre conventions are in :mod:`visionpad.conventions`."""

from __future__ import annotations

import numpy as np
import torch


def scale_K(K, sx: float, sy: float):
    """Intrinsics after resizing an image by (sx, sy) with pixel-area semantics.

    OpenCV convention (integer = pixel centre): ``fx' = sx*fx``, ``cx' = sx*(cx+0.5) - 0.5``.
    Works for numpy ``[..., 3, 3]`` and torch ``[..., 3, 3]``.
    """
    K2 = K.copy() if isinstance(K, np.ndarray) else K.clone()
    K2[..., 0, 0] = K[..., 0, 0] * sx
    K2[..., 0, 1] = K[..., 0, 1] * sx
    K2[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K2[..., 1, 1] = K[..., 1, 1] * sy
    K2[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K2


def K_opencv_to_raster(K: torch.Tensor) -> torch.Tensor:  # [..., 3, 3]
    """OpenCV K (integer = pixel centre) -> rasterizer K (pixel (i, j) sampled at i+0.5, j+0.5).

    The rasterizer evaluates pixel column u at continuous coordinate u + 0.5 of its K; for that
    point to be the OpenCV pixel centre u, the principal point moves by +0.5.
    """
    K2 = K.clone()
    K2[..., 0, 2] = K[..., 0, 2] + 0.5
    K2[..., 1, 2] = K[..., 1, 2] + 0.5
    return K2


def nearest_view_neighbours(T_ref_cam: torch.Tensor, k: int = 2) -> torch.Tensor:  # [V, 4, 4] -> [V, k]
    """For every camera, the k other cameras whose optical axes (camera +z) are closest in angle:
    on a surround rig these are the left and right neighbours, whose images overlap its edges."""
    V = T_ref_cam.shape[0]
    if V <= k:
        raise ValueError(f"{V} camera(s): need more than k={k} for view neighbours")
    axis = T_ref_cam[:, :3, 2]
    cos = axis @ axis.T
    cos = cos - 3.0 * torch.eye(V, dtype=cos.dtype, device=cos.device)  # never itself (cos >= -1 > -2)
    return cos.topk(k, dim=1).indices
