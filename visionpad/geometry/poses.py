"""Rigid transforms as 4x4 ``T_<to>_<from>`` matrices (see :mod:`visionpad.conventions`)."""

from __future__ import annotations

import numpy as np
import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix


def quat_to_rotmat_np(q) -> np.ndarray:
    """(w, x, y, z) quaternion -> 3x3 rotation matrix, float64, via kornia (normalises)."""
    q_t = torch.as_tensor(np.asarray(q, dtype=np.float64)).reshape(-1, 4)
    return quaternion_to_rotation_matrix(q_t).reshape(*np.shape(q)[:-1], 3, 3).numpy()


def pose_matrix_np(translation, rotation_wxyz) -> np.ndarray:
    """nuScenes (translation, rotation) record -> 4x4 float64 ``T_<parent>_<child>``."""
    T = np.eye(4, dtype=np.float64)
    T[:3, :3] = quat_to_rotmat_np(rotation_wxyz)
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def pose_matrices_np(translations, rotations_wxyz) -> np.ndarray:
    """Many records at once: [M, 3] translations and [M, 4] (w, x, y, z) -> [M, 4, 4] float64
    (one kornia call instead of M: the per-call overhead dominated prep's scan)."""
    t = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    if len(t):
        T[:, :3, :3] = quat_to_rotmat_np(np.asarray(rotations_wxyz, dtype=np.float64).reshape(-1, 4))
        T[:, :3, 3] = t
    return T


def invert_rigid_np(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid or similarity ``[..., 4, 4]`` transform (R = s Q, Q orthonormal):
    R^-1 = R^T / s^2. (np.linalg.inv costs ~1 ms per call here through OpenBLAS threading.)"""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    s2 = np.einsum("...ij,...ij->...", R, R)[..., None, None] / 3.0
    Rinv = np.swapaxes(R, -1, -2) / s2
    out = np.zeros_like(T)
    out[..., :3, :3] = Rinv
    out[..., :3, 3:] = -Rinv @ t
    out[..., 3, 3] = 1.0
    return out


def invert_rigid(T: torch.Tensor) -> torch.Tensor:  # [..., 4, 4]
    """Torch inverse of a rigid or similarity transform ``[..., 4, 4]``."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rinv = torch.linalg.inv(R)
    top = torch.cat([Rinv, -Rinv @ t], dim=-1)
    bottom = torch.zeros_like(T[..., 3:, :])
    bottom[..., 3] = 1
    return torch.cat([top, bottom], dim=-2)


def yaw_quat(yaw: float) -> list[float]:
    """(w, x, y, z) of a rotation by ``yaw`` about +z."""
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def rotmat_to_quat_np(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> (w, x, y, z) with w >= 0, via kornia."""
    from kornia.geometry.conversions import rotation_matrix_to_quaternion

    q = rotation_matrix_to_quaternion(torch.as_tensor(R, dtype=torch.float64)[None])[0].numpy()
    return q if q[0] >= 0 else -q
