"""The real nuScenes sensor rig (log n015, Singapore) that the synthetic world mounts.

Values of the calibrated_sensor records of nuScenes log n015 (as in mmdetection3d's nuScenes demo info). Intrinsics are for
1600x900 and are scaled to the chosen resolution with :func:`visionpad.geometry.camera.scale_K`.
"""

from __future__ import annotations

import numpy as np

from visionpad.geometry.camera import scale_K

REAL_WIDTH, REAL_HEIGHT = 1600, 900

# channel: (fx, cx, cy, translation cam->ego, quaternion cam->ego (w,x,y,z), trigger offset ms)
CAMERAS = {
    "CAM_FRONT": (1266.417, 816.267, 491.507, (1.7008, 0.0159, 1.5110), (0.4998, -0.5030, 0.4998, -0.4974), -35.5),
    "CAM_FRONT_RIGHT": (1260.847, 807.968, 495.334, (1.5508, -0.4934, 1.4957), (0.2060, -0.2027, 0.6825, -0.6714), -27.6),
    "CAM_FRONT_LEFT": (1272.598, 826.615, 479.752, (1.5239, 0.4946, 1.5093), (0.6757, -0.6736, 0.2121, -0.2112), -43.1),
    "CAM_BACK": (809.221, 829.220, 481.778, (0.0283, 0.0035, 1.5791), (0.5038, -0.4974, -0.4942, 0.5046), -10.4),
    "CAM_BACK_LEFT": (1256.741, 792.113, 492.776, (1.0357, 0.4848, 1.5910), (0.6924, -0.7032, -0.1165, 0.1120), -0.5),
    "CAM_BACK_RIGHT": (1259.514, 807.253, 501.196, (1.0149, -0.4806, 1.5624), (0.1228, -0.1324, -0.7004, 0.6905), -20.1),
}

LIDAR_TRANSLATION = (0.9437, 0.0, 1.8402)
LIDAR_ROTATION = (0.7071068, 0.0, 0.0, -0.7071068)  # about -90 deg yaw, as the real LIDAR_TOP
LIDAR_ELEVATIONS_DEG = np.linspace(-30.0, 10.0, 32)
LIDAR_AZIMUTHS = 360
LIDAR_MAX_RANGE_M = 70.0

CAMERA_HZ = 12
LIDAR_HZ = 20
KEYFRAME_HZ = 2
LIDAR_PERIOD_US = 1_000_000 // LIDAR_HZ


def intrinsics(channel: str, width: int, height: int) -> np.ndarray:
    """3x3 K of ``channel`` at ``width x height`` (OpenCV convention)."""
    fx, cx, cy = CAMERAS[channel][:3]
    K = np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])
    return scale_K(K, width / REAL_WIDTH, height / REAL_HEIGHT)


def camera_tick(frame_index: int) -> int:
    """Lidar tick (50 ms grid) on which camera frame ``frame_index`` fires: 12 exposures spread
    as evenly as possible over 20 lidar scans, so consecutive frames are 50 or 100 ms apart and
    every 6th camera frame lands exactly on a key-frame tick (every 10th)."""
    return (frame_index * LIDAR_HZ) // CAMERA_HZ
