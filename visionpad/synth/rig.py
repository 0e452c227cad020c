"""The sensor rigs the synthetic world mounts (``visionpad synth --rig NAME``, :data:`RIGS`).

The default is the real nuScenes rig: values of the calibrated_sensor records of nuScenes log n015 (as in
mmdetection3d's nuScenes demo info), intrinsics for 1600x900 scaled to the chosen resolution with
:func:`visionpad.geometry.camera.scale_K`. The others are the rigs users bring in nuScenes format: a ring of generic
cameras, a Lyft-like rig of mixed sizes with a telephoto camera and PNG images, and a key-frame-only rig with float
timestamps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visionpad.geometry.camera import scale_K
from visionpad.geometry.poses import rotmat_to_quat_np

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


# ------------------------------------------------------------------------------------------------- rigs
@dataclass(frozen=True)
class CameraSpec:
    """One camera of a rig: pinhole intrinsics at its own reference size, its mount on the ego and its trigger."""

    fx: float
    cx: float
    cy: float
    translation: tuple            # cam -> ego (m)
    rotation: tuple               # cam -> ego quaternion (w, x, y, z)
    offset_ms: float              # trigger offset from the lidar tick
    size: tuple = (REAL_WIDTH, REAL_HEIGHT)   # (W, H) of its images on the real rig


@dataclass(frozen=True)
class Rig:
    """A sensor rig the synthetic world can mount: its cameras in writing order, the rig size that ``--width x
    --height`` stands for (each camera keeps its own size relative to it), rates and the file conventions."""

    name: str
    cameras: dict                 # channel -> CameraSpec
    ref_size: tuple = (REAL_WIDTH, REAL_HEIGHT)
    camera_hz: int = CAMERA_HZ
    keyframe_hz: int = KEYFRAME_HZ
    fileformat: str = "jpg"       # jpg | png
    float_timestamps: bool = False  # Lyft-style float microseconds in sample / sample_data / ego_pose
    about: str = ""

    def image_size(self, channel: str, width: int, height: int) -> tuple[int, int]:
        """(w, h) of ``channel``'s images when the rig's reference size is written as ``width x height``."""
        cw, ch = self.cameras[channel].size
        return max(1, int(round(cw * width / self.ref_size[0]))), max(1, int(round(ch * height / self.ref_size[1])))

    def intrinsics(self, channel: str, width: int, height: int) -> np.ndarray:
        """3x3 K of ``channel`` at its image size for ``width x height`` (OpenCV convention)."""
        c = self.cameras[channel]
        w, h = self.image_size(channel, width, height)
        K = np.array([[c.fx, 0.0, c.cx], [0.0, c.fx, c.cy], [0.0, 0.0, 1.0]])
        return scale_K(K, w / c.size[0], h / c.size[1])

    def camera_tick(self, frame_index: int) -> int:
        """Lidar tick (50 ms grid) on which camera frame ``frame_index`` fires: ``camera_hz`` exposures spread as
        evenly as possible over LIDAR_HZ scans (for 12 Hz: 50 or 100 ms apart, every 6th on a key-frame tick)."""
        return (frame_index * LIDAR_HZ) // self.camera_hz


def _facing(yaw_deg: float) -> tuple:
    """cam -> ego quaternion (w, x, y, z) of a level camera looking along ego yaw ``yaw_deg`` (x right, y down,
    z forward in the camera; x forward, y left, z up in the ego frame)."""
    a = np.deg2rad(yaw_deg)
    fwd = np.array([np.cos(a), np.sin(a), 0.0])
    right = np.array([np.sin(a), -np.cos(a), 0.0])
    R = np.stack([right, np.array([0.0, 0.0, -1.0]), fwd], 1)
    return tuple(float(x) for x in rotmat_to_quat_np(R))


def _nuscenes() -> Rig:
    return Rig("nuscenes", {ch: CameraSpec(*v) for ch, v in CAMERAS.items()},
               about="the nuScenes six (log n015), 12 Hz sweeps between 2 Hz key frames, JPEG")


RING_CAMERAS = 8
RING_FX = 1142.0        # 70 deg horizontal field of view at 1600 px: neighbouring cameras (45 deg apart) overlap


def _ring() -> Rig:
    cams = {}
    for i in range(RING_CAMERAS):
        yaw = 360.0 * i / RING_CAMERAS
        a = np.deg2rad(yaw)
        cams[f"CAMERA_{i}"] = CameraSpec(RING_FX, 800.0, 450.0, (1.0 + 0.5 * np.cos(a), 0.5 * np.sin(a), 1.6),
                                         _facing(yaw), -5.0 * i)
    return Rig("ring8", cams, about="eight generic cameras CAMERA_0..7 on a ring, 45 deg apart, 12 Hz, JPEG")


# Lyft Level 5's rig in nuScenes format: 1920x1080 front cameras, 1224x1024 others, a telephoto CAM_FRONT_ZOOMED
# (fx about 3960 px against about 1110); here with PNG images, as T4-format converters write them.
LYFT_WIDE, LYFT_SIDE = (1920, 1080), (1224, 1024)


def _mixed() -> Rig:
    side = lambda yaw, t, off: CameraSpec(1110.0, 612.0, 512.0, t, _facing(yaw), off, LYFT_SIDE)
    cams = {
        "CAM_FRONT": CameraSpec(1110.0, 960.0, 540.0, (1.70, 0.0, 1.50), _facing(0.0), -35.0, LYFT_WIDE),
        "CAM_FRONT_ZOOMED": CameraSpec(3960.0, 960.0, 540.0, (1.70, 0.10, 1.50), _facing(0.0), -33.0, LYFT_WIDE),
        "CAM_FRONT_LEFT": side(55.0, (1.55, 0.50, 1.50), -43.0),
        "CAM_FRONT_RIGHT": side(-55.0, (1.55, -0.50, 1.50), -27.0),
        "CAM_BACK_LEFT": side(110.0, (1.00, 0.50, 1.55), -1.0),
        "CAM_BACK_RIGHT": side(-110.0, (1.00, -0.50, 1.55), -20.0),
        "CAM_BACK": side(180.0, (0.05, 0.0, 1.55), -10.0),
    }
    return Rig("mixed", cams, ref_size=LYFT_WIDE, fileformat="png",
               about="Lyft-like: 7 cameras, 1920x1080 fronts and 1224x1024 others, a telephoto CAM_FRONT_ZOOMED, PNG")


KEYFRAME_ONLY_HZ = 5    # Lyft Level 5: key frames only, about 5 Hz, camera images of a key frame staggered ~83 ms


def _keyframes() -> Rig:
    cams = {ch: CameraSpec(*v[:5], -83.0 * i / (len(CAMERAS) - 1)) for i, (ch, v) in enumerate(CAMERAS.items())}
    return Rig("keyframes", cams, camera_hz=KEYFRAME_ONLY_HZ, keyframe_hz=KEYFRAME_ONLY_HZ, float_timestamps=True,
               about="key frames only at 5 Hz (no sweeps), float microsecond timestamps, images staggered over 83 ms")


T4_HZ = 10    # TIER IV's T4 datasets: key frames only, at 10 Hz


def _t4() -> Rig:
    cams = {ch: CameraSpec(*v[:5], -10.0 * i / (len(CAMERAS) - 1)) for i, (ch, v) in enumerate(CAMERAS.items())}
    return Rig("t4", cams, camera_hz=T4_HZ, keyframe_hz=T4_HZ,
               about="TIER IV T4 layout: a collection of one dataroot per scene (<id>/0/annotation, data/<CHANNEL>), "
                     "key frames only at 10 Hz, LIDAR_CONCAT, T4 category names, no map expansion")


RIGS = {r.name: r for r in (_nuscenes(), _ring(), _mixed(), _keyframes(), _t4())}
DEFAULT_RIG = "nuscenes"


def get_rig(name: str) -> Rig:
    if name not in RIGS:
        raise ValueError(f"unknown rig {name!r}; rigs: {', '.join(RIGS)}")
    return RIGS[name]
