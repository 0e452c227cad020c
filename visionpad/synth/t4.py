"""A synthetic world in TIER IV's T4 layout (``visionpad synth --rig t4``): a collection folder of one dataroot per
recorded scene, the shape Autoware's T4 datasets have.

Each scene of a world written with the ``t4`` rig (the nuScenes six cameras, every frame a key frame at 10 Hz)
becomes ``<out>/<dataset_id>/0/``: its tables in ``annotation/`` (the devkit's version folder), its sensor files
under ``data/<CHANNEL>/``, the LiDAR channel ``LIDAR_CONCAT`` (T4's merged point cloud, five float32 a point) with
a sweep at key frames only, one ego pose per frame shared by every sensor's record of it, T4-style category names
(``T4_CATEGORIES``; ``docs/examples/t4_class_map.json`` maps them to the detection classes) and no map expansion
(T4 maps are Lanelet2 files, not the nuScenes map expansion). The records are the world's own, filtered per scene
and relinked, so the devkit reads each dataroot as it reads a T4 dataset.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from visionpad.conventions import LIDAR_CHANNEL
from visionpad.io_utils import atomic_write_json

T4_LIDAR = "LIDAR_CONCAT"
T4_VERSION = "annotation"
# nuScenes category -> the T4-style name the converted tables carry
T4_CATEGORIES = {"vehicle.car": "car", "vehicle.truck": "truck", "vehicle.bus.rigid": "bus", "vehicle.bus.bendy": "bus",
                 "vehicle.trailer": "trailer", "vehicle.construction": "construction_vehicle",
                 "vehicle.bicycle": "bicycle", "vehicle.motorcycle": "motorcycle",
                 "human.pedestrian.adult": "pedestrian.adult", "human.pedestrian.child": "pedestrian.child",
                 "human.pedestrian.construction_worker": "pedestrian.construction_worker",
                 "movable_object.barrier": "barrier", "movable_object.trafficcone": "traffic_cone",
                 "human.pedestrian.wheelchair": "pedestrian.wheelchair", "human.pedestrian.stroller": "pedestrian.stroller",
                 "human.pedestrian.personal_mobility": "pedestrian.personal_mobility",
                 "human.pedestrian.police_officer": "pedestrian.police_officer", "animal": "animal",
                 "vehicle.emergency.ambulance": "emergency_vehicle", "vehicle.emergency.police": "emergency_vehicle",
                 "movable_object.pushable_pullable": "pushable_pullable", "movable_object.debris": "debris",
                 "static_object.bicycle_rack": "bicycle_rack"}
TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")


def dataset_id(index: int, scene: dict) -> str:
    """The folder name of one scene's dataset (T4 names datasets by an id; here its order and the scene's name)."""
    return f"t4-{index:03d}-{scene['name']}"


def _relinked(records: list) -> list:
    """sample_data of one channel, sorted by time, prev/next linked among themselves."""
    records = sorted(records, key=lambda r: r["timestamp"])
    for i, r in enumerate(records):
        r["prev"] = records[i - 1]["token"] if i else ""
        r["next"] = records[i + 1]["token"] if i + 1 < len(records) else ""
    return records


def _shared_frame_poses(sample_data: list, lidar: list) -> list:
    """T4 records one ego pose per frame, which every sensor's sample_data of that frame references: each key-frame
    record of a sample takes its ``lidar`` record's ego pose (the images were rendered at their own camera times, so a
    camera's pose in the table is the frame's, as in a T4 dataset, not its own)."""
    lidar_pose = {r["sample_token"]: r["ego_pose_token"] for r in lidar if r["is_key_frame"]}
    return [{**r, "ego_pose_token": lidar_pose.get(r["sample_token"], r["ego_pose_token"])} if r["is_key_frame"]
            else r for r in sample_data]


def to_t4(world: Path, out: Path, version: str) -> list[Path]:
    """Split the nuScenes-layout world ``world`` (tables in ``world/version``) into one T4-layout dataroot per scene
    under ``out``, moving its sensor files (``world`` is a staging folder); returns the dataroots (each read with
    version ``annotation``)."""
    t = {name: json.loads((world / version / f"{name}.json").read_text()) for name in TABLES}
    sensor_of = {c["token"]: c["sensor_token"] for c in t["calibrated_sensor"]}
    channel_of = {s["token"]: s["channel"] for s in t["sensor"]}
    sensors = [{**s, "channel": T4_LIDAR if s["channel"] == LIDAR_CHANNEL else s["channel"]} for s in t["sensor"]]
    categories = [{**c, "name": T4_CATEGORIES.get(c["name"], c["name"])} for c in t["category"]]
    roots = []
    for k, scene in enumerate(sorted(t["scene"], key=lambda s: s["name"])):
        root = out / dataset_id(k, scene) / "0"
        samples = [s for s in t["sample"] if s["scene_token"] == scene["token"]]
        stoks = {s["token"] for s in samples}
        by_channel: dict = {}
        for sd in t["sample_data"]:
            ch = channel_of[sensor_of[sd["calibrated_sensor_token"]]]
            if sd["sample_token"] in stoks and (sd["is_key_frame"] or ch != LIDAR_CHANNEL):  # LiDAR at key frames only
                new_ch = T4_LIDAR if ch == LIDAR_CHANNEL else ch
                src = world / sd["filename"]
                name = Path(sd["filename"]).name.replace(f"__{ch}__", f"__{new_ch}__")
                rec = {**sd, "filename": f"data/{new_ch}/{name}"}
                dst = root / rec["filename"]
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)   # each sensor file belongs to one scene: moved out of the staging world
                by_channel.setdefault(new_ch, []).append(rec)
        sample_data = _shared_frame_poses([r for ch in sorted(by_channel) for r in _relinked(by_channel[ch])],
                                          by_channel.get(T4_LIDAR, []))
        pose_toks = {r["ego_pose_token"] for r in sample_data}
        calib_toks = {r["calibrated_sensor_token"] for r in sample_data}
        anns = [a for a in t["sample_annotation"] if a["sample_token"] in stoks]
        inst_toks = {a["instance_token"] for a in anns}
        log = [lg for lg in t["log"] if lg["token"] == scene["log_token"]]
        maps = [{**m, "log_tokens": [scene["log_token"]]} for m in t["map"] if scene["log_token"] in m["log_tokens"]]
        for m in maps:   # the world's one semantic-prior map serves every log: copied into each dataset
            (root / m["filename"]).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(world / m["filename"], root / m["filename"])
        own = {"scene": [scene], "sample": samples, "sample_data": sample_data,
               "ego_pose": [p for p in t["ego_pose"] if p["token"] in pose_toks],
               "calibrated_sensor": [c for c in t["calibrated_sensor"] if c["token"] in calib_toks],
               "sensor": sensors, "category": categories, "attribute": t["attribute"], "visibility": t["visibility"],
               "instance": [i for i in t["instance"] if i["token"] in inst_toks], "sample_annotation": anns,
               "log": log, "map": maps}
        (root / T4_VERSION).mkdir(parents=True, exist_ok=True)
        for name, rows in own.items():
            atomic_write_json(root / T4_VERSION / f"{name}.json", rows, indent=None)
        roots.append(root)
    return roots
