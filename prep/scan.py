"""Read a nuScenes dataroot through the real devkit into plain per-scene records.

Only the nuScenes schema is used (never the synthetic generator's internals): every pose is
composed from the record that the image itself points to (its own calibrated_sensor and its own
ego_pose), and camera chains are walked with the devkit's ``prev``/``next`` links.
"""

from __future__ import annotations

import io
import json
from array import array
import logging
import contextlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from visionpad.conventions import LIDAR_CHANNEL, camera_order, select_cameras
from visionpad.geometry.poses import invert_rigid_np, pose_matrices_np, pose_matrix_np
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
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "sample_data.json").is_file())
        raise PrepError(f"version folder {str(root / version)!r} not found (versions here: {found or 'none'})")
    from nuscenes.nuscenes import NuScenes

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return NuScenes(version=version, dataroot=str(root), verbose=False)
    except KeyError as e:  # the devkit's reverse index follows a link to a record that is not there
        where = dangling_link(root / version, str(e.args[0]) if e.args else "")
        raise PrepError(f"nuscenes-devkit could not load {version} from {dataroot}: "
                        f"{where or f'KeyError: {e}'}") from e
    except (AssertionError, FileNotFoundError, IndexError, json.JSONDecodeError, Exception) as e:
        raise PrepError(f"nuscenes-devkit could not load {version} from {dataroot}: {type(e).__name__}: {e}") from e


def dangling_link(folder: Path, token: str) -> str | None:
    """Which record links to ``token`` that no table holds: "sample_data X: its calibrated_sensor_token T is not in
    calibrated_sensor.json" (None when no record does)."""
    for f in sorted(folder.glob("*.json")):
        try:
            rows = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        for r in rows if isinstance(rows, list) else []:
            for k, v in (r.items() if isinstance(r, dict) else ()):
                if v == token and k.endswith("_token"):
                    return f"{f.stem} {r.get('token')}: its {k} {token} is not in {k[:-len('_token')]}.json"
    return None


# The median gap between consecutive images of one camera, in the tables' unit, that says "microseconds": camera
# rates from 0.2 Hz to 1 kHz. Nanoseconds put it above (a 12 Hz camera: 8.3e7), seconds below (0.083).
MICROSECOND_GAP_RANGE = (1_000, 5_000_000)


def timestamp_us(value, where: str) -> int:
    """A table's timestamp as integer microseconds: ints pass, floats (Lyft writes ``1556675185903083.2``) are
    rounded to the nearest microsecond (ties to even); anything else is a PrepError naming ``where``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
        raise PrepError(f"{where}: timestamp {value!r} is not a number of microseconds")
    return value if isinstance(value, int) else int(round(value))


def check_time_unit(gaps: list, table: str = "sample_data.json") -> None:
    """PrepError unless the median of ``gaps`` (consecutive images of one camera, in the tables' own unit) is a
    microsecond gap (MICROSECOND_GAP_RANGE)."""
    if not len(gaps):
        return
    med = float(np.median(np.asarray(gaps)))
    lo, hi = MICROSECOND_GAP_RANGE
    if not lo <= med <= hi:
        unit = "nanoseconds" if med > hi else "seconds or milliseconds"
        raise PrepError(f"{table} timestamp: the median gap between consecutive images of a camera is {med:.6g}, "
                        f"expected microseconds ({lo}-{hi}); these look like {unit}")


def _get(nusc, table: str, tok: str):
    """The record ``tok`` of ``table``, None when the table has none (a link out of an extract)."""
    if not tok:
        return None
    try:
        return nusc.get(table, tok)
    except KeyError:
        return None


def _need(nusc, table: str, tok: str, whose: str) -> dict:
    rec = _get(nusc, table, tok)
    if rec is None:
        raise PrepError(f"{whose}: its {table} {tok!r} is not in {table}.json")
    return rec


def _pose(rec) -> list[float]:
    return pose_matrix_np(rec["translation"], rec["rotation"]).reshape(-1).tolist()


def camera_channels(nusc, cameras=None) -> list[str]:
    """The rig's cameras: the sensor table's ``camera`` sensors in ``camera_order``, or ``cameras`` of them (in
    that order; PrepError naming the ones the table lacks)."""
    have = camera_order(s["channel"] for s in nusc.sensor if s["modality"] == "camera")
    chosen, unknown = select_cameras(have, cameras)
    if unknown:
        raise PrepError(f"--cameras: {', '.join(unknown)} not among the camera sensors of sensor.json "
                        f"({', '.join(have) or 'none'})")
    return chosen


def lidar_channels(nusc, lidar: str | None = None) -> tuple[str, ...]:
    """The LiDAR channel(s) whose sweeps each key frame carries: ``lidar`` when given (comma-separated lidar sensors
    of the sensor table; with several, their points are merged into the first one's frame, :func:`_keyframe`), else
    ``LIDAR_TOP`` when the table has it, else its only lidar sensor; () when it has none (prep says so once).
    PrepError naming the lidar sensors when several are there and none is chosen."""
    have = sorted(s["channel"] for s in nusc.sensor if s["modality"] == "lidar")
    if lidar:
        chosen = tuple(dict.fromkeys(c.strip() for c in lidar.split(",") if c.strip()))
        unknown = [c for c in chosen if c not in have]
        if unknown or not chosen:
            named = ", ".join(unknown) or repr(lidar)
            raise PrepError(f"--lidar {named}: not among the lidar sensors of sensor.json ({', '.join(have) or 'none'})")
        return chosen
    if LIDAR_CHANNEL in have:
        return (LIDAR_CHANNEL,)
    if len(have) == 1:
        return (have[0],)
    if not have:
        return ()
    raise PrepError(f"sensor.json lists {len(have)} lidar sensors ({', '.join(have)}) and none is {LIDAR_CHANNEL}: "
                    "choose one with --lidar, or several to merge (--lidar A,B)")


class _Notices:
    """One warning per scene, channel and kind of broken link."""

    def __init__(self, scene: str):
        self.scene, self.seen = scene, set()

    def __call__(self, channel: str, kind: str, msg: str, *args) -> None:
        if (channel, kind) not in self.seen:
            self.seen.add((channel, kind))
            logger.warning("scene %s %s: " + msg, self.scene, channel, *args)


def _scene_samples(nusc, scene, by_scene: dict, note: _Notices) -> list[dict]:
    """The scene's samples along its next links from ``first_sample_token``; where the first one is not in the
    table (an extract), the scene's samples by time; a link out of the table ends the walk."""
    s = _get(nusc, "sample", scene["first_sample_token"])
    if s is None:
        note("-", "first", "first_sample_token %s is not in sample.json; its samples are taken by time",
             scene["first_sample_token"])
        return sorted(by_scene.get(scene["token"], []), key=lambda r: r["timestamp"])
    samples = [s]
    while samples[-1]["next"]:
        nxt = _get(nusc, "sample", samples[-1]["next"])
        if nxt is None:
            note("-", "sample", "next sample %s is not in sample.json; the scene ends at %s", samples[-1]["next"],
                 samples[-1]["token"])
            break
        samples.append(nxt)
    return samples


def _step(nusc, sd: dict, direction: str, sample_set: set, seen: set, ch: str, note: _Notices):
    """The image ``direction`` (prev / next) of ``sd``; None at the chain's end, at an image already taken (a link
    cycle), or where the link leaves the scene or the table (one notice per scene, channel and kind)."""
    tok = sd[direction]
    if not tok or tok in seen:
        return None
    nxt = _get(nusc, "sample_data", tok)
    if nxt is None:
        note(ch, direction + "-table", "%s link %s is not in sample_data.json; chain cut", direction, tok)
    elif nxt["sample_token"] not in sample_set:
        note(ch, direction + "-scene", "%s link leaves the scene at %s; chain cut", direction, sd["token"])
        nxt = None
    return nxt


def _chain(nusc, first: dict, sample_set: set, seen: set, ch: str, note: _Notices) -> list[dict]:
    """One run of a camera's images, in time order: back from ``first`` along prev, then on along next, never
    through an image in ``seen`` (which it joins)."""
    seen.add(first["token"])
    back = [first]
    while (prev := _step(nusc, back[-1], "prev", sample_set, seen, ch, note)) is not None:
        seen.add(prev["token"])
        back.append(prev)
    chain = back[::-1]
    while (nxt := _step(nusc, chain[-1], "next", sample_set, seen, ch, note)) is not None:
        seen.add(nxt["token"])
        chain.append(nxt)
    return chain


def _segments(nusc, scene, samples: list, sample_set: set, ch: str, note: _Notices) -> list[list[dict]]:
    """A camera's images in the scene as runs of linked images, in time order: a run starts from each key frame's
    image not reached yet, so a link cut in the middle of a scene loses only the sweeps between two key frames."""
    seen: set = set()
    runs = []
    for s in samples:
        tok = s["data"].get(ch)
        if not tok or tok in seen:
            continue
        first = _get(nusc, "sample_data", tok)
        if first is None:
            note(ch, "key", "key-frame image %s of sample %s is not in sample_data.json", tok, s["token"])
            continue
        runs.append(_chain(nusc, first, sample_set, seen, ch, note))
    return sorted(runs, key=lambda r: r[0]["timestamp"])


def _camera_records(nusc, scene, chain: list[dict], ch: str) -> list[dict]:
    whose = lambda sd: f"sample_data {sd['token']} ({ch}, scene {scene['name']})"
    cs_recs = [_need(nusc, "calibrated_sensor", sd["calibrated_sensor_token"], whose(sd)) for sd in chain]
    ep_recs = [_need(nusc, "ego_pose", sd["ego_pose_token"], whose(sd)) for sd in chain]
    T_ec = pose_matrices_np([c["translation"] for c in cs_recs], [c["rotation"] for c in cs_recs])
    T_ge = pose_matrices_np([e["translation"] for e in ep_recs], [e["rotation"] for e in ep_recs])
    ts = [timestamp_us(sd["timestamp"], whose(sd)) for sd in chain]
    out = []
    for i, sd in enumerate(chain):
        cs = cs_recs[i]
        K = np.asarray(cs["camera_intrinsic"], np.float64).reshape(-1)
        if K.shape != (9,):
            raise PrepError(f"calibrated_sensor {cs['token']} ({ch}): camera_intrinsic has {K.size} values, expected "
                            "a 3x3 matrix")
        rec = {
            "token": sd["token"], "scene_token": scene["token"], "scene_name": scene["name"],
            "sample_token": sd["sample_token"], "channel": ch, "timestamp_us": ts[i],
            "is_key_frame": bool(sd["is_key_frame"]), "prev_token": chain[i - 1]["token"] if i > 0 else "",
            "next_token": chain[i + 1]["token"] if i + 1 < len(chain) else "",
            "prev_gap_us": ts[i] - ts[i - 1] if i > 0 else -1,
            "next_gap_us": ts[i + 1] - ts[i] if i + 1 < len(chain) else -1,
            "K": K.tolist(), "T_ego_cam": T_ec[i].reshape(-1).tolist(), "T_global_ego": T_ge[i].reshape(-1).tolist(),
            "width": int(sd["width"]), "height": int(sd["height"]),
            "source_width": int(sd["width"]), "source_height": int(sd["height"]),
            "filename": sd["filename"], "ego_pose_token": sd["ego_pose_token"],
            "calibrated_sensor_token": sd["calibrated_sensor_token"],
        }
        dist = distortion_of(cs, ch)
        if dist:  # only where the tables carry one: a nuScenes record (and its shard spec) stays as it was
            rec["distortion"] = dist
        out.append(rec)
    return out


def distortion_of(cs: dict, ch: str) -> list[float]:
    """The OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])`` of a calibrated_sensor record
    (nuImages' ``camera_distortion``, T4's ``distortion``), [] when it has none or all are zero; PrepError for a
    model OpenCV's undistortion does not take."""
    d = cs.get("camera_distortion", cs.get("distortion")) or []
    try:
        d = [float(x) for x in d]
    except (TypeError, ValueError):
        raise PrepError(f"calibrated_sensor {cs['token']} ({ch}): camera_distortion is not a list of numbers") from None
    if not any(d):
        return []
    if len(d) not in DISTORTION_LENGTHS or not all(np.isfinite(d)):
        raise PrepError(f"calibrated_sensor {cs['token']} ({ch}): camera_distortion has {len(d)} coefficients; "
                        f"expected {', '.join(map(str, DISTORTION_LENGTHS))} finite values (OpenCV's pinhole model: "
                        "k1 k2 p1 p2 [k3 [k4 k5 k6]]); fisheye lenses are not supported")
    return d


DISTORTION_LENGTHS = (4, 5, 8)


def box_velocity(nusc, ann_tok: str):
    """The devkit's ``box_velocity``; where an annotation's prev/next link points out of the table (an extract) the
    devkit raises KeyError, and the same centred difference is taken over the neighbours that exist."""
    try:
        return nusc.box_velocity(ann_tok)
    except KeyError:
        pass
    cur = nusc.get("sample_annotation", ann_tok)
    prev = _get(nusc, "sample_annotation", cur["prev"]) or cur
    nxt = _get(nusc, "sample_annotation", cur["next"]) or cur
    if prev is nxt:
        return np.array([np.nan] * 3)
    t = lambda a: 1e-6 * nusc.get("sample", a["sample_token"])["timestamp"]
    dt = t(nxt) - t(prev)
    if dt <= 0 or dt > VELOCITY_MAX_DT_S:
        return np.array([np.nan] * 3)
    return (np.asarray(nxt["translation"]) - np.asarray(prev["translation"])) / dt


VELOCITY_MAX_DT_S = 1.5  # the devkit's box_velocity max_time_diff


def scan_scene(nusc, scene, channels=None, by_scene=None, gaps=None, lidar=(LIDAR_CHANNEL,)) -> SceneRecords:
    """One scene's records. ``channels``: the cameras taken (default: every camera of the sensor table);
    ``by_scene``: scene token -> its samples (for a scene whose first sample is missing); ``gaps`` collects the raw
    timestamp gaps between consecutive images of a camera (for :func:`check_time_unit`); ``lidar``: the LiDAR
    channels of every key frame (:func:`lidar_channels`)."""
    out = SceneRecords(token=scene["token"], name=scene["name"])
    note = _Notices(scene["name"])
    samples = _scene_samples(nusc, scene, by_scene or {}, note)
    if not samples:
        raise PrepError(f"scene {scene['name']}: no sample of it in sample.json")
    sample_set = {s["token"] for s in samples}
    channels = [ch for ch in (channels or camera_channels(nusc)) if any(ch in s["data"] for s in samples)]
    for ch in channels:
        for chain in _segments(nusc, scene, samples, sample_set, ch, note):
            if gaps is not None:
                gaps.extend(b["timestamp"] - a["timestamp"] for a, b in zip(chain, chain[1:]))
            out.cams.extend(_camera_records(nusc, scene, chain, ch))
            out.files.extend((c["filename"], c["token"], "camera") for c in out.cams[-len(chain):])
    log = _need(nusc, "log", scene["log_token"], f"scene {scene['name']}")
    location = log["location"]
    pose_of = {c["token"]: c["T_global_ego"] for c in out.cams if c["is_key_frame"]}
    attr_name = {a["token"]: a["name"] for a in nusc.attribute}
    for s in samples:
        out.keyframes.append(_keyframe(nusc, scene, s, channels, location, pose_of, attr_name, out.files, lidar))
    check_names(out, location)
    return out


def _merged_sweeps(nusc, scene, s, chans, rec, files) -> list[dict]:
    """The key frame's sweeps of the other chosen LiDARs: their files and the transform of their points into the
    first LiDAR's frame at the key frame (through each sweep's own calibration and ego pose and the global frame),
    which the shard writer applies when it merges them."""
    T_global_ref = np.reshape(rec["lidar_T_global_ego"], (4, 4)) @ np.reshape(rec["lidar_T_ego_lidar"], (4, 4))
    out = []
    for ch in chans:
        tok = s["data"][ch]
        sd = _need(nusc, "sample_data", tok, f"sample {s['token']} {ch}")
        whose = f"sample_data {tok} ({ch}, scene {scene['name']})"
        pose = _need(nusc, "ego_pose", sd["ego_pose_token"], whose)
        calib = _need(nusc, "calibrated_sensor", sd["calibrated_sensor_token"], whose)
        T_global_sensor = (pose_matrix_np(pose["translation"], pose["rotation"])
                           @ pose_matrix_np(calib["translation"], calib["rotation"]))
        out.append({"filename": sd["filename"], "T_ref_sensor": (invert_rigid_np(T_global_ref) @ T_global_sensor)
                    .reshape(-1).tolist()})
        files.append((sd["filename"], tok, "lidar"))
    return out


def _keyframe(nusc, scene, s, channels, location, pose_of, attr_name, files, lidar=(LIDAR_CHANNEL,)) -> dict:
    present = [ch for ch in lidar if s["data"].get(ch)]
    lidar = present[0] if present else None
    lidar_tok = s["data"][lidar] if lidar else ""
    first_cam = next((s["data"][ch] for ch in channels if ch in s["data"]), "")
    rec = {"sample_token": s["token"], "scene_token": scene["token"], "scene_name": scene["name"],
           "timestamp_us": timestamp_us(s["timestamp"], f"sample {s['token']}"), "prev_sample": s["prev"],
           "next_sample": s["next"], "cam_channels": channels, "cam_tokens": [s["data"].get(ch, "") for ch in channels],
           "lidar_token": lidar_tok, "lidar_filename": "",
           "lidar_T_ego_lidar": np.eye(4).reshape(-1).tolist(), "lidar_T_global_ego": np.eye(4).reshape(-1).tolist(),
           # the map patch's frame: the reference camera's key-frame ego pose (``prep.map_vectors``)
           "map_location": location, "map_T_global_ref": pose_of.get(first_cam, [])}
    if lidar_tok:
        sd = _need(nusc, "sample_data", lidar_tok, f"sample {s['token']} {lidar}")
        whose = f"sample_data {lidar_tok} ({lidar}, scene {scene['name']})"
        rec["lidar_T_ego_lidar"] = _pose(_need(nusc, "calibrated_sensor", sd["calibrated_sensor_token"], whose))
        rec["lidar_T_global_ego"] = _pose(_need(nusc, "ego_pose", sd["ego_pose_token"], whose))
        rec["lidar_filename"] = sd["filename"]
        files.append((sd["filename"], lidar_tok, "lidar"))
        rec["lidar_extra"] = _merged_sweeps(nusc, scene, s, present[1:], rec, files)
    boxes = []
    for ann_tok in s["anns"]:
        a = _need(nusc, "sample_annotation", ann_tok, f"sample {s['token']}")
        v = box_velocity(nusc, ann_tok)
        attrs = [attr_name[t] for t in a["attribute_tokens"] if t in attr_name]
        boxes.append({"token": ann_tok, "instance_token": a["instance_token"], "category": a["category_name"],
                      "attribute": attrs[0] if attrs else "",
                      "center": [float(x) for x in a["translation"]], "size_wlh": [float(x) for x in a["size"]],
                      "rotation_wxyz": [float(x) for x in a["rotation"]], "velocity": [float(x) for x in v],
                      "num_lidar_pts": int(a["num_lidar_pts"])})
    rec["boxes"] = boxes
    return rec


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


# what reading a record with a field of another type raises in the scan (a table is someone else's JSON)
BAD_RECORD = (TypeError, ValueError, KeyError, AttributeError, IndexError)


def scan(nusc, split: str | None, cameras=None, lidar: str | None = None):
    """:func:`scan_records`, with a record whose field has another type than the tables' (any JSON may be in a
    stranger's table) a PrepError naming the table, record and field (:mod:`.table_records`)."""
    from .table_records import first_bad_field

    try:
        yield from scan_records(nusc, split, cameras, lidar)
    except BAD_RECORD as e:
        where = first_bad_field(nusc)
        raise PrepError(where or f"{nusc.dataroot}/{nusc.version}: a table record prep could not read "
                        f"({type(e).__name__}: {(str(e).splitlines() or [''])[0][:160]})") from None


def scan_records(nusc, split: str | None, cameras=None, lidar: str | None = None):
    """Every scene (of ``split``) in name order, with the cameras ``cameras`` (default: all of the sensor table), one
    :class:`SceneRecords` at a time: the caller keeps what it needs of each, so memory does not grow with the images.
    The time unit of the whole dataset is checked after the last scene (:func:`check_time_unit`)."""
    names = resolve_split(split, nusc.dataroot, nusc.version)
    scenes = sorted((s for s in nusc.scene if names is None or s["name"] in names), key=lambda s: s["name"])
    if not scenes:
        raise PrepError(f"no scene of split {split!r} in {nusc.dataroot}/{nusc.version}")
    channels = camera_channels(nusc, cameras)
    if not channels:
        raise PrepError(f"{nusc.dataroot}/{nusc.version}/sensor.json lists no camera sensor")
    by_scene: dict = {}
    for s in nusc.sample:
        by_scene.setdefault(s["scene_token"], []).append(s)
    channel = lidar_channels(nusc, lidar)
    if not channel:
        logger.warning("%s/%s: sensor.json lists no lidar sensor: key frames carry no points, and rendered depth has "
                       "no LiDAR to be scored against", nusc.dataroot, nusc.version)
    elif channel != (LIDAR_CHANNEL,):
        logger.info("LiDAR of every key frame: %s%s", ", ".join(channel),
                    f" (merged in {channel[0]}'s frame)" if len(channel) > 1 else "")
    gaps = array("d")  # 8 bytes a gap, not a Python number: 9 MB at trainval size
    for s in scenes:
        yield scan_scene(nusc, s, channels, by_scene, gaps, channel)
    check_time_unit(gaps)
