"""A dataset's own category names mapped to the ten nuScenes detection classes (config ``class_map=FILE``,
``visionpad finetune --class-map FILE``), so that a rig whose tables name other categories (Lyft: ``car``,
``other_vehicle``, ``emergency_vehicle``, ...) trains the detector and is scored by the devkit's DetectionEval.

The file is a JSON object ``{category: detection class or null}``; null leaves the category out (never trained,
never scored). A category the file does not list maps by the default rule (:func:`classes.detection_name`: the
devkit's ``category_to_detection_name``, or the class itself where a category is named like one)."""

from __future__ import annotations

import json
from pathlib import Path

from .classes import DETECTION_CLASSES, detection_name

MAX_CLASS_MAP_BYTES = 1 << 20

# the nuScenes category the devkit's category_to_detection_name maps to each class: what a mapped box is called
# when the devkit's own ground-truth loader reads it
REPRESENTATIVE_CATEGORY = {
    "car": "vehicle.car", "truck": "vehicle.truck", "bus": "vehicle.bus.rigid", "trailer": "vehicle.trailer",
    "construction_vehicle": "vehicle.construction", "pedestrian": "human.pedestrian.adult",
    "motorcycle": "vehicle.motorcycle", "bicycle": "vehicle.bicycle", "traffic_cone": "movable_object.trafficcone",
    "barrier": "movable_object.barrier"}
LEFT_OUT_CATEGORY = "animal"  # a nuScenes category of no detection class

# Lyft Level 5's nine categories (its nuScenes-format tables): the example of docs/examples/lyft_class_map.json
LYFT_CLASS_MAP = {"car": "car", "truck": "truck", "bus": "bus", "other_vehicle": "construction_vehicle",
                  "emergency_vehicle": "car", "pedestrian": "pedestrian", "motorcycle": "motorcycle",
                  "bicycle": "bicycle", "animal": None}


class ClassMapError(ValueError):
    pass


def read_class_map(path) -> dict:
    """{category: detection class or None} of a class-map file; ClassMapError naming the file and entry."""
    p = Path(path)
    try:
        if p.stat().st_size > MAX_CLASS_MAP_BYTES:
            raise ClassMapError(f"class_map {path}: more than {MAX_CLASS_MAP_BYTES} bytes; a class map is a small "
                                "JSON object")
        data = json.loads(p.read_text())
    except OSError as e:
        raise ClassMapError(f"class_map {path}: cannot read ({e.strerror})") from None
    except ValueError as e:
        raise ClassMapError(f"class_map {path}: not JSON ({e})") from None
    if not isinstance(data, dict):
        raise ClassMapError(f"class_map {path}: expected a JSON object of category -> detection class or null")
    for k, v in data.items():
        if v is not None and v not in DETECTION_CLASSES:
            raise ClassMapError(f"class_map {path}: {k!r} -> {v!r} is not a detection class "
                                f"({', '.join(DETECTION_CLASSES)}) or null")
    return data


def mapped_name(category: str, class_map: dict | None) -> str | None:
    """The detection class of ``category`` under ``class_map`` (None: left out)."""
    if class_map and category in class_map:
        return class_map[category]
    return detection_name(category)


def devkit_category(category: str, class_map: dict | None) -> str:
    """The nuScenes category name under which the devkit's loader scores ``category`` as its mapped class."""
    name = mapped_name(category, class_map)
    return LEFT_OUT_CATEGORY if name is None else REPRESENTATIVE_CATEGORY[name]
