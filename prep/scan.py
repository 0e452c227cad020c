"""Read a nuScenes dataroot through the real devkit into plain per-scene records.

Only the nuScenes schema is used (never the synthetic generator's internals): every pose is
composed from the record that the image itself points to (its own calibrated_sensor and its own
ego_pose), and camera chains are walked with the devkit's ``prev``/``next`` links.
"""

from __future__ import annotations

import io
import json
import logging
import contextlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from visionpad.conventions import CAMERA_CHANNELS, LIDAR_CHANNEL
from visionpad.geometry.poses import pose_matrices_np, pose_matrix_np
from visionpad.safe_paths import UnsafeName, check_name, relative_file
from visionpad.shards.splits import resolve_split

from .errors import PrepError

logger = logging.getLogger(__name__)


@dataclass
class SceneRecords:
    token: str
    name: str
    cams: list = field(default_factory=list)       # dicts, ordered by channel then timestamp
    keyframes: list = field(default_factory=list)  # dicts, ordered by timestamp
    files: list = field(default_factory=list)      # (relative filename, token, kind) that must exist


def load_nuscenes(dataroot: str, version: str):
    """The devkit's NuScenes, or a PrepError that says what is wrong with dataroot/version."""
    root = Path(dataroot)
    if not root.is_dir():
        raise PrepError(f"dataroot {dataroot!r} is not a directory")
    if not (root / version).is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise PrepError(f"version folder {str(root / version)!r} not found (versions here: {found or 'none'})")
    from nuscenes.nuscenes import NuScenes

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return NuScenes(version=version, dataroot=str(root), verbose=False)
    except (AssertionError, FileNotFoundError, KeyError, IndexError, json.JSONDecodeError, Exception) as e:
        raise PrepError(f"nuscenes-devkit could not load {version} from {dataroot}: {type(e).__name__}: {e}") from e


def _pose(rec) -> list[float]:
    return pose_matrix_np(rec["translation"], rec["rotation"]).reshape(-1).tolist()


def _camera_channels(nusc, sample) -> list[str]:
    chans = [ch for ch, tok in sample["data"].items() if nusc.get("sample_data", tok)["sensor_modality"] == "camera"]
    order = {c: i for i, c in enumerate(CAMERA_CHANNELS)}
    return sorted(chans, key=lambda c: (order.get(c, len(order)), c))


def scan_scene(nusc, scene) -> SceneRecords:
    out = SceneRecords(token=scene["token"], name=scene["name"])
    samples = []
    tok = scene["first_sample_token"]
    while tok:
        s = nusc.get("sample", tok)
        samples.append(s)
        tok = s["next"]
    sample_set = {s["token"] for s in samples}
    channels = _camera_channels(nusc, samples[0])
    for ch in channels:
        sd = nusc.get("sample_data", samples[0]["data"][ch])
        while sd["prev"]:
            prev = nusc.get("sample_data", sd["prev"])
            if prev["sample_token"] not in sample_set:
                logger.warning("scene %s %s: prev link leaves the scene at %s; chain cut", scene["name"], ch, sd["token"])
                break
            sd = prev
        chain = [sd]
        while chain[-1]["next"]:
            nxt = nusc.get("sample_data", chain[-1]["next"])
            if nxt["sample_token"] not in sample_set:
                logger.warning("scene %s %s: next link leaves the scene at %s; chain cut", scene["name"], ch, chain[-1]["token"])
                break
            chain.append(nxt)
        cs_recs = [nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]) for sd in chain]
        ep_recs = [nusc.get("ego_pose", sd["ego_pose_token"]) for sd in chain]
        T_ec = pose_matrices_np([c["translation"] for c in cs_recs], [c["rotation"] for c in cs_recs])
        T_ge = pose_matrices_np([e["translation"] for e in ep_recs], [e["rotation"] for e in ep_recs])
        for i, sd in enumerate(chain):
            cs = cs_recs[i]
            prev_tok = chain[i - 1]["token"] if i > 0 else ""
            next_tok = chain[i + 1]["token"] if i + 1 < len(chain) else ""
            out.cams.append({
                "token": sd["token"], "scene_token": scene["token"], "scene_name": scene["name"],
                "sample_token": sd["sample_token"], "channel": ch, "timestamp_us": int(sd["timestamp"]),
                "is_key_frame": bool(sd["is_key_frame"]), "prev_token": prev_tok, "next_token": next_tok,
                "prev_gap_us": int(sd["timestamp"] - chain[i - 1]["timestamp"]) if i > 0 else -1,
                "next_gap_us": int(chain[i + 1]["timestamp"] - sd["timestamp"]) if next_tok else -1,
                "K": np.asarray(cs["camera_intrinsic"], np.float64).reshape(-1).tolist(),
                "T_ego_cam": T_ec[i].reshape(-1).tolist(), "T_global_ego": T_ge[i].reshape(-1).tolist(),
                "width": int(sd["width"]), "height": int(sd["height"]),
                "source_width": int(sd["width"]), "source_height": int(sd["height"]),
                "filename": sd["filename"], "ego_pose_token": sd["ego_pose_token"],
                "calibrated_sensor_token": sd["calibrated_sensor_token"],
            })
            out.files.append((sd["filename"], sd["token"], "camera"))
    attr_name = {a["token"]: a["name"] for a in nusc.attribute}
    location = nusc.get("log", scene["log_token"])["location"]
    pose_of = {c["token"]: c["T_global_ego"] for c in out.cams if c["is_key_frame"]}
    for i, s in enumerate(samples):
        lidar_tok = s["data"].get(LIDAR_CHANNEL, "")
        rec = {"sample_token": s["token"], "scene_token": scene["token"], "scene_name": scene["name"],
               "timestamp_us": int(s["timestamp"]), "prev_sample": s["prev"], "next_sample": s["next"],
               "cam_channels": channels, "cam_tokens": [s["data"][ch] for ch in channels],
               "lidar_token": lidar_tok, "lidar_filename": "",
               "lidar_T_ego_lidar": np.eye(4).reshape(-1).tolist(), "lidar_T_global_ego": np.eye(4).reshape(-1).tolist(),
               # the map patch's frame: the first camera's key-frame ego pose (``prep.map_vectors``)
               "map_location": location, "map_T_global_ref": pose_of.get(s["data"].get(channels[0], ""), [])}
        if lidar_tok:
            sd = nusc.get("sample_data", lidar_tok)
            rec["lidar_T_ego_lidar"] = _pose(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]))
            rec["lidar_T_global_ego"] = _pose(nusc.get("ego_pose", sd["ego_pose_token"]))
            rec["lidar_filename"] = sd["filename"]
            out.files.append((sd["filename"], lidar_tok, "lidar"))
        boxes = []
        for ann_tok in s["anns"]:
            a = nusc.get("sample_annotation", ann_tok)
            v = nusc.box_velocity(ann_tok)
            boxes.append({"token": ann_tok, "instance_token": a["instance_token"], "category": a["category_name"],
                          "attribute": attr_name[a["attribute_tokens"][0]] if a["attribute_tokens"] else "",
                          "center": [float(x) for x in a["translation"]], "size_wlh": [float(x) for x in a["size"]],
                          "rotation_wxyz": [float(x) for x in a["rotation"]], "velocity": [float(x) for x in v],
                          "num_lidar_pts": int(a["num_lidar_pts"])})
        rec["boxes"] = boxes
        out.keyframes.append(rec)
    check_names(out, location)
    return out


def check_names(out: SceneRecords, location: str) -> None:
    """PrepError unless every name that becomes a path is safe: the tokens, channel, scene and location names
    (one path component each) and every file name (relative, inside the dataroot). Files from someone else's
    dataroot are never read outside it, and their names never write outside an output folder."""
    try:
        check_name(out.name, f"scene {out.token!r:.40} name")
        check_name(location, f"scene {out.name} log location")
        for c in out.cams:
            for k in ("token", "scene_token", "sample_token", "channel"):
                check_name(c[k], f"sample_data {c['token']!r:.40} {k}")
        for fn, tok, kind in out.files:
            relative_file(fn, f"{kind} sample_data {tok}")
        for kf in out.keyframes:
            check_name(kf["sample_token"], f"scene {out.name} sample token")
    except UnsafeName as e:
        raise PrepError(str(e)) from None


def scan(nusc, split: str | None) -> list[SceneRecords]:
    """Every scene (of ``split``) in name order."""
    names = resolve_split(split, nusc.dataroot, nusc.version)
    scenes = sorted((s for s in nusc.scene if names is None or s["name"] in names), key=lambda s: s["name"])
    if not scenes:
        raise PrepError(f"no scene of split {split!r} in {nusc.dataroot}/{nusc.version}")
    return [scan_scene(nusc, s) for s in scenes]
