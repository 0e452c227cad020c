"""The ten nuScenes detection classes and the attribute rule of the usual camera detectors.

Class names and order are the devkit's ``detection_cvpr_2019`` config; categories map to them with
the devkit's own ``category_to_detection_name``.
"""

from __future__ import annotations

import math

DETECTION_CLASSES = ("car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle",
                     "bicycle", "traffic_cone", "barrier")
CLASS_INDEX = {c: i for i, c in enumerate(DETECTION_CLASSES)}

# Attributes are predicted from class + speed (mmdetection3d / CenterPoint's rule for nuScenes):
# a class's default attribute below, or its moving attribute above ATTRIBUTE_MOVING_MPS.
ATTRIBUTE_MOVING_MPS = 0.2
_MOVING = {"car": "vehicle.moving", "truck": "vehicle.moving", "bus": "vehicle.moving", "trailer": "vehicle.moving",
           "construction_vehicle": "vehicle.moving", "pedestrian": "pedestrian.moving",
           "motorcycle": "cycle.with_rider", "bicycle": "cycle.with_rider"}
_DEFAULT = {"car": "vehicle.parked", "truck": "vehicle.parked", "bus": "vehicle.moving",
            "trailer": "vehicle.parked", "construction_vehicle": "vehicle.parked",
            "pedestrian": "pedestrian.standing", "motorcycle": "cycle.without_rider",
            "bicycle": "cycle.without_rider", "traffic_cone": "", "barrier": ""}

# BGR colours for pictures (one per class, distinct on dark backgrounds)
CLASS_COLORS_BGR = {"car": (255, 158, 0), "truck": (80, 127, 255), "bus": (80, 180, 255), "trailer": (0, 215, 255),
                    "construction_vehicle": (140, 230, 240), "pedestrian": (230, 0, 230),
                    "motorcycle": (60, 20, 220), "bicycle": (255, 61, 99), "traffic_cone": (47, 79, 255),
                    "barrier": (180, 180, 180)}


def detection_name(category: str) -> str | None:
    """nuScenes category (``vehicle.car``) -> detection class (``car``) by the devkit's own rule, or None (not
    evaluated); a category named like a detection class (``car``, as Lyft's tables and a class map write them) is
    that class."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    if category in CLASS_INDEX:
        return category
    return category_to_detection_name(category) if category else None


def attribute_for(name: str, vx: float, vy: float) -> str:
    """The attribute a submission carries for a box of class ``name`` moving at (vx, vy) m/s."""
    if name in _MOVING and math.hypot(vx, vy) > ATTRIBUTE_MOVING_MPS:
        return _MOVING[name]
    return _DEFAULT[name]
