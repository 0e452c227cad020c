"""LiDAR points into camera images (numpy, data side): the depth targets of the C+L pre-training term and the
ground truth of the depth evaluation, one function for both.

The chain is the devkit's ``NuScenes.map_pointcloud_to_image``: LIDAR_TOP frame -> ego at the sweep's time ->
global -> ego at the image's time -> camera, i.e. ``T_cam_lidar = inv(T_global_ego[cam] T_ego_cam)
T_global_ego[lidar] T_ego_lidar``, each image through its own ego pose. Depth is the camera z. A point lands on
the pixel whose centre is nearest (OpenCV convention: integer coordinates are pixel centres, so pixel index =
round(u)); where several land on one pixel the nearest wins.
"""

from __future__ import annotations

import numpy as np

from visionpad.geometry.poses import invert_rigid_np

# Depth window of the supervision: 1 m is the devkit's map_pointcloud_to_image min_dist (returns nearer than that
# are the ego vehicle's own body); 64 m is the far end of UniPAD's / VisionPAD's rendered depth_range.
LIDAR_DEPTH_MIN_M = 1.0
LIDAR_DEPTH_MAX_M = 64.0


def T_cam_lidar(T_global_ego_cam: np.ndarray, T_ego_cam: np.ndarray, T_global_ego_lidar: np.ndarray,
                T_ego_lidar: np.ndarray) -> np.ndarray:  # [4,4] each (or [V,4,4] for the camera side)
    """LIDAR_TOP frame -> camera frame through both timestamped ego poses (float64)."""
    return invert_rigid_np(T_global_ego_cam @ T_ego_cam) @ (T_global_ego_lidar @ T_ego_lidar)


def project_points(points_lidar: np.ndarray, T_cam_lidar_: np.ndarray, K: np.ndarray, min_depth: float):
    """points [N,>=3] (lidar frame) -> (uv [M,2] float pixel coordinates, z [M], index [M] into points) of the
    points in front of the camera deeper than ``min_depth``."""
    p = points_lidar[:, :3].astype(np.float64) @ T_cam_lidar_[:3, :3].T + T_cam_lidar_[:3, 3]
    idx = np.flatnonzero(p[:, 2] > min_depth)
    p = p[idx]
    uv = p @ K.T
    return uv[:, :2] / uv[:, 2:3], p[:, 2], idx


def lidar_depth_map(points_lidar: np.ndarray, T_cam_lidar_: np.ndarray, K: np.ndarray, width: int, height: int,
                    min_depth: float = 0.1, max_depth: float = np.inf) -> np.ndarray:
    """Sparse z-depth [H, W] (float32) of the points within (min_depth, max_depth]; 0 = no point."""
    uv, z, _ = project_points(points_lidar, T_cam_lidar_, K, min_depth)
    u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    ok = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (z <= max_depth)
    u, v, z = u[ok], v[ok], z[ok]
    order = np.argsort(-z, kind="stable")  # far first, so the nearest is written last
    d = np.zeros((height, width), np.float32)
    d[v[order], u[order]] = z[order]
    return d
