"""Write the synthetic world as a nuScenes v1.0 dataroot that the real devkit loads.

Layout: ``<dataroot>/<version>/*.json`` (the 13 tables), ``samples/`` and ``sweeps/`` (camera
JPEGs, LIDAR_TOP ``.pcd.bin``), ``maps/<md5>.png``; the map expansion v1.3,
``maps/expansion/<location>.json`` (``synth.street_map``: the scenes of one location on disjoint cells of its
map, ``scene_origin``); semantic occupancy in the Occ3D-nuScenes layout,
``<dataroot>/gts/<scene_name>/<sample_token>/labels.npz`` (see ``visionpad.synth.occupancy``). Ground
truth that neither has lives beside the tables, in ``<dataroot>/visionpad_gt/`` (see ``GT_README``).
"""

from __future__ import annotations

import hashlib
import logging
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from visionpad.conventions import LIDAR_CHANNEL
from visionpad.geometry.camera import scale_K
from kornia.geometry.conversions import rotation_matrix_to_quaternion
import torch

from visionpad.geometry.poses import pose_matrices_np, rotmat_to_quat_np, quat_to_rotmat_np, yaw_quat
from visionpad.io_utils import atomic_write_bytes, atomic_write_json
from visionpad.occupancy.classes import FREE
from visionpad.occupancy.labels import OccLabels, labels_path, write_labels
from visionpad.shards.splits import SPLITS_OF_VERSION
from visionpad.synth import gt as synth_gt
from visionpad.synth import occupancy as synth_occ
from visionpad.synth import raycast, real_bytes, rig, street_map, world

logger = logging.getLogger(__name__)

CATEGORIES = [
    "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.wheelchair",
    "human.pedestrian.stroller", "human.pedestrian.personal_mobility", "human.pedestrian.police_officer",
    "human.pedestrian.construction_worker", "animal", "vehicle.car", "vehicle.motorcycle", "vehicle.bicycle",
    "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.truck", "vehicle.construction",
    "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.trailer", "movable_object.barrier",
    "movable_object.trafficcone", "movable_object.pushable_pullable", "movable_object.debris",
    "static_object.bicycle_rack",
]
ATTRIBUTES = ["vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down"]
VISIBILITY = [("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100")]
LOCATIONS = ["singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage"]
BASE_TIMESTAMP_US = 1_532_402_927_000_000
SCENE_SPACING_US = 200_000_000
ANNOTATION_RANGE_M = 50.0
MOVING_SPEED_MPS = 0.2
CALIB_ROT_JITTER_RAD = np.deg2rad(0.2)
CALIB_TRANS_JITTER_M = 0.01
TRIGGER_JITTER_US = 300
WORLD_VERSION = 2            # what a given set of options generates: 2 = the street map (painted ground, map
                             # expansion, disjoint scene cells); worlds written before it carry none (version 1)
MAX_SPEED_MPS = 8.0          # world.make_scene's fastest ego
MAP_MARGIN_M = 20.0          # between the map extents of two scenes of one location
MAP_ORIGIN_M = 500.0         # the first cell's corner, from the map frame's origin

GT_README = {
    "images/<sample_data_token>.npz": {
        "depth": "float32 [H, W]: camera-frame z depth in metres at each pixel centre; 0 = no surface (sky)",
        "velocity": "float16 [H, W, 3]: world-frame velocity (m/s) of the surface seen at each pixel",
        "object": "int32 [H, W]: object index hit (-1 ground, -2 sky)",
    },
    "occupancy/<sample_token>.npz": {
        "labels": "uint8 [X, Y, Z]: 0 free, 1 ground (solid below the road), 2 structure, 3 vehicle, "
                  "4 pedestrian, 5 barrier (the grid of the per-voxel velocity; semantic occupancy is gts/)",
        "velocity": "float16 [X, Y, Z, 2]: world-frame (vx, vy) m/s of the occupying object",
        "grid_min": "[3] metres, ego frame of the LIDAR_TOP key frame", "grid_max": "[3]", "voxel_size": "metres",
        "T_global_ego": "4x4 ego pose of the LIDAR_TOP key frame",
    },
}


@dataclass
class SynthOptions:
    """Options of ``visionpad synth``. Deterministic for a given value of every field."""

    out: str
    version: str = "v1.0-mini"
    scenes: int = 4
    seconds: float = 6.0
    width: int = 320
    height: int = 180
    seed: int = 0
    drop_prob: float = 0.03
    jpeg_quality: int = 92
    supersample: int = 2
    occ_min: tuple = (-32.0, -32.0, -2.0)
    occ_max: tuple = (32.0, 32.0, 4.0)
    occ_voxel: float = 0.5
    cross_traffic: int = 0       # vehicles per scene crossing ahead on a side street (see world.make_scene)
    all_classes: bool = False    # add the other nuScenes detection classes (world._add_detection_classes)
    val_fraction: float = 0.25   # v1.0-trainval only: share of the scenes named from the devkit's val split
    scene_offset: int = 0        # v1.0-trainval only: > 0 writes scenes offset .. offset+scenes-1 of the generator
                                 # (content and tokens), all named from the devkit's train split after its first
                                 # ``offset`` names: unlabelled scenes that no world of ``offset`` scenes holds
    occ3d: bool = True           # write gts/<scene>/<sample>/labels.npz (Occ3D-nuScenes format, ~1.3 s per key frame)
    side_streets: float = 0.5    # share of the scenes with a side street (every scene with cross_traffic has one)
    map_expansion: bool = True   # write maps/expansion/<location>.json (nuScenes map expansion v1.3)
    workers: int = 1
    rig: str = rig.DEFAULT_RIG   # the sensor rig mounted (synth.rig.RIGS): its cameras, sizes, rates, file format
    placeholder: bool = False    # metadata scale only: every table as usual, but no pixels rendered (one shared
                                 # placeholder JPEG and LIDAR_TOP file, hard-linked under every filename; no
                                 # visionpad_gt, no Occ3D labels; see PLACEHOLDER_LIDAR_PTS)
    placeholder_bytes: str = "tiny"  # with placeholder: "tiny" (the hard links above) or "real": every JPEG camera
                                     # file its own ~150 KB at 1600x900 (synth.real_bytes), nuScenes' bytes per image


PLACEHOLDER_LIDAR_PTS = 1      # num_lidar_pts of an annotation in a placeholder world (not a count: the devkit's
                               # detection eval drops boxes with 0 points, and no points are cast)
PLACEHOLDER_DIR = "visionpad_gt/placeholder"
PLACEHOLDER_BYTES = ("tiny", "real")


def placeholder_files(root: Path, width: int, height: int) -> dict[str, Path]:
    """The shared placeholder files of a placeholder world: {".jpg" / ".png": a mid-grey width x height image,
    ".pcd.bin": a LIDAR_TOP scan of 64 points on a 10 m ring}; written once, every blob file is a hard link to one."""
    d = root / PLACEHOLDER_DIR
    d.mkdir(parents=True, exist_ok=True)
    grey = np.full((height, width, 3), 128, np.uint8)
    jpg, png = (cv2.imencode(e, grey)[1].tobytes() for e in (".jpg", ".png"))
    a = np.linspace(-np.pi, np.pi, 64, endpoint=False)
    pts = np.stack([10 * np.cos(a), 10 * np.sin(a), np.zeros_like(a), np.full_like(a, 15.0), np.zeros_like(a)], 1)
    out = {".jpg": d / f"camera_{width}x{height}.jpg", ".png": d / f"camera_{width}x{height}.png",
           ".pcd.bin": d / "lidar.pcd.bin"}
    for ext, data in ((".jpg", jpg), (".png", png), (".pcd.bin", pts.astype(np.float32).tobytes())):
        if not out[ext].exists() or out[ext].read_bytes() != data:
            atomic_write_bytes(out[ext], data)
    return out


def _link(src: Path, dst: Path) -> None:
    """``dst`` as a hard link to ``src`` (a copy where the file system has no hard links)."""
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        dst.write_bytes(src.read_bytes())


def token(seed: int, *parts) -> str:
    return hashlib.md5(("/".join(map(str, (seed,) + parts))).encode()).hexdigest()


def scene_names(n: int, version: str = "v1.0-mini", val_fraction: float = 0.25) -> list[str]:
    """Official scene names, so that the devkit's splits apply to the synthetic world.

    ``v1.0-mini``: mini_val then mini_train names first, then other official names.
    ``v1.0-trainval``: round(val_fraction * n) names (at least 1) from the devkit's ``val`` split
    (mini_val's two first), the rest from ``train``; ``DetectionEval(eval_set='val')`` then scores
    exactly the val scenes."""
    from nuscenes.utils.splits import mini_train, mini_val, train, val

    if version.endswith("trainval"):
        if n < 2:
            raise ValueError(f"a v1.0-trainval world needs at least 2 scenes (one train, one val), got {n}")
        vals = list(mini_val) + [s for s in val if s not in mini_val]
        # the devkit's val split has 150 names: a world as large as trainval (850) takes all of them
        n_val = min(n - 1, max(1, int(round(val_fraction * n))), len(vals))
        return vals[:n_val] + list(train)[: n - n_val]
    names = list(mini_val) + list(mini_train)
    extra = [s for pair in zip(val, train) for s in pair if s not in names]
    return (names + extra)[:n]


def offset_scene_names(n: int, offset: int) -> list[str]:
    """The names of a ``scene_offset`` world: the devkit's train names offset .. offset+n-1. A v1.0-trainval world of
    ``offset`` scenes names its train scenes from train[:offset - n_val] and its val scenes from the val split, so
    none of these is among its names, and its scene indices (content, tokens) are 0 .. offset-1."""
    from nuscenes.utils.splits import train

    if offset + n > len(train):
        raise ValueError(f"scene_offset {offset} + {n} scenes is more than the devkit's {len(train)} train names")
    return list(train)[offset:offset + n]


def own_splits(names: list[str], val_fraction: float) -> dict:
    """``<version>/splits.json`` of a world whose version the devkit has no splits for (``v1.01-train``, as Lyft's):
    {"train": [...], "val": [...]}, the first round(val_fraction * n) scenes (at least one, never all) val."""
    n_val = min(len(names) - 1, max(1, int(round(val_fraction * len(names)))))
    return {"train": names[n_val:], "val": names[:n_val]}


def scene_cell_m(seconds: float) -> float:
    """Side of the square map cell one scene occupies: its map reaches MAP_BEHIND_M behind the start, the path plus
    MAP_AHEAD_M ahead, and the side street SIDE_STREET_LEN_M across, in any direction from the start."""
    reach = max(street_map.MAP_BEHIND_M, MAX_SPEED_MPS * seconds + street_map.MAP_AHEAD_M)
    return float(np.ceil(2 * (reach + street_map.SIDE_STREET_LEN_M + MAP_MARGIN_M) / 100.0) * 100.0)


def scene_origin(idx: int, n_scenes: int, seconds: float) -> np.ndarray:
    """Start point [2] of scene ``idx``: the centre of its own cell on its location's map, so that no two scenes of
    one location share any part of the map (scene idx is at location idx % 4, slot idx // 4, row-major)."""
    per_loc = -(-n_scenes // len(LOCATIONS))
    cols = max(1, int(np.ceil(np.sqrt(per_loc))))
    slot = idx // len(LOCATIONS)
    cell = scene_cell_m(seconds)
    return MAP_ORIGIN_M + cell * (np.array([slot % cols, slot // cols], float) + 0.5)


def _pose_record(tok: str, T: np.ndarray, ts: int | None = None) -> dict:
    rec = {"token": tok, "translation": [float(x) for x in T[:3, 3]],
           "rotation": [float(x) for x in rotmat_to_quat_np(T[:3, :3])]}
    if ts is not None:
        rec["timestamp"] = int(ts)
    return rec


def _ego_poses(scene: world.Scene, tsecs) -> tuple[np.ndarray, np.ndarray]:
    """(T_global_ego [N, 4, 4], its (w, x, y, z) [N, 4]) at scene times ``tsecs``: one batched kornia call each way
    (the same values as one call per pose; the per-call overhead was most of a placeholder world's cost)."""
    poses = [scene.ego_pose(t) for t in tsecs]
    T = pose_matrices_np([[xy[0], xy[1], 0.0] for xy, _ in poses], [yaw_quat(yaw) for _, yaw in poses])
    if not len(T):
        return T, np.zeros((0, 4))
    q = rotation_matrix_to_quaternion(torch.as_tensor(T[:, :3, :3]))
    return T, torch.where(q[:, :1] >= 0, q, -q).numpy()


def _ego_record(tok: str, T: np.ndarray, q: np.ndarray, ts: int) -> dict:
    return {"token": tok, "translation": [float(x) for x in T[:3, 3]], "rotation": [float(x) for x in q],
            "timestamp": int(ts)}


def _pixel_rays(K: np.ndarray, w: int, h: int) -> np.ndarray:
    """Camera-frame rays with z = 1 through OpenCV pixel centres, row-major [h*w, 3]."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(w * h)], 1)
    return pix @ np.linalg.inv(K).T


def _render_camera(scene, t, T_global_cam, K, opt: SynthOptions, size=None, fileformat="jpg"):
    w, h = size or (opt.width, opt.height)
    ss = opt.supersample
    R, o = T_global_cam[:3, :3], T_global_cam[:3, 3]
    rays = _pixel_rays(K, w, h)
    dirs = rays @ R.T
    # a view cone (2 % wider) that contains every pixel ray, for culling boxes
    cos_half = float(np.min(rays[:, 2] / np.linalg.norm(rays, axis=1))) * 0.98
    fwd = R[:, 2]
    depth, hit, local, axis = raycast.cast(scene, t, o, dirs, forward=fwd, cos_half_fov=cos_half)
    if ss > 1:
        Kss = scale_K(K, ss, ss)
        dss = _pixel_rays(Kss, w * ss, h * ss) @ R.T
        _, hss, lss, ass = raycast.cast(scene, t, o, dss, forward=fwd, cos_half_fov=cos_half)
        rgb = raycast.shade(scene, hss, lss, ass, dss).reshape(h * ss, w * ss, 3)
        rgb = cv2.resize(rgb.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    else:
        rgb = raycast.shade(scene, hit, local, axis, dirs).reshape(h, w, 3)
    depth = np.where(np.isfinite(depth), depth, 0.0).reshape(h, w).astype(np.float32)
    vel = raycast.velocity_of(scene, hit).reshape(h, w, 3).astype(np.float16)
    bgr = (np.clip(rgb[..., ::-1], 0, 1) * 255 + 0.5).astype(np.uint8)
    params = [cv2.IMWRITE_JPEG_QUALITY, opt.jpeg_quality] if fileformat == "jpg" else []
    ok, jpg = cv2.imencode("." + fileformat, bgr, params)
    assert ok
    return jpg.tobytes(), depth, vel, hit.reshape(h, w).astype(np.int32)


def _render_lidar(scene, t, T_global_lidar):
    el = np.deg2rad(rig.LIDAR_ELEVATIONS_DEG)
    az = np.linspace(-np.pi, np.pi, rig.LIDAR_AZIMUTHS, endpoint=False)
    E, A = np.meshgrid(el, az, indexing="ij")
    d_l = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    ring = np.repeat(np.arange(len(el)), len(az)).astype(np.float32)
    R, o = T_global_lidar[:3, :3], T_global_lidar[:3, 3]
    s, hit, _, _ = raycast.cast(scene, t, o, d_l @ R.T, max_dist=rig.LIDAR_MAX_RANGE_M)
    keep = np.isfinite(s) & (s < rig.LIDAR_MAX_RANGE_M)
    p = d_l[keep] * s[keep, None]
    inten = np.where(hit[keep] >= 0, 60.0, 15.0).astype(np.float32)
    pts = np.concatenate([p.astype(np.float32), inten[:, None], ring[keep, None]], 1)
    return pts.astype(np.float32), hit[keep]


def _calibration(rng, channel, the_rig: rig.Rig):
    if channel == LIDAR_CHANNEL:
        t, q, K = rig.LIDAR_TRANSLATION, rig.LIDAR_ROTATION, []
    else:
        c = the_rig.cameras[channel]
        t, q, K = c.translation, c.rotation, None
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = rng.uniform(-1, 1) * CALIB_ROT_JITTER_RAD
    dq = np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * axis])
    R = quat_to_rotmat_np(np.asarray(q, float)) @ quat_to_rotmat_np(dq)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t) + rng.uniform(-1, 1, 3) * CALIB_TRANS_JITTER_M
    return T, K


def occ3d_labels(scene, tsec, T_ge, calib, opt: SynthOptions) -> OccLabels:
    """The key frame's Occ3D labels: semantics, and the visibility from the rig's cameras and LIDAR_TOP."""
    sem = synth_occ.semantics(scene, tsec, T_ge)
    occupied = sem != FREE
    the_rig = rig.get_rig(opt.rig)
    cams = [(calib[ch][1], calib[ch][2], *the_rig.image_size(ch, opt.width, opt.height)) for ch in the_rig.cameras]
    return OccLabels(sem, synth_occ.lidar_mask(scene, tsec, T_ge, calib[LIDAR_CHANNEL][1], occupied),
                     synth_occ.camera_mask(scene, tsec, T_ge, cams, occupied))


def world_scene(opt: SynthOptions, idx: int) -> tuple[world.Scene, np.random.Generator]:
    """Scene ``idx`` of the world ``opt`` describes, and its random stream (which goes on to the sensors)."""
    rng = np.random.default_rng([opt.seed, idx])
    side = opt.cross_traffic > 0 or np.random.default_rng([opt.seed, idx, world.SIDE_STREET_STREAM]).random() < \
        opt.side_streets
    scene = world.make_scene(rng, opt.seconds, seed=opt.seed * 1000 + idx, cross_traffic=opt.cross_traffic,
                             all_classes=opt.all_classes, side_street=side,
                             start_xy=scene_origin(idx, opt.scenes, opt.seconds))
    return scene, rng


def _attribute(kind: int, moving: bool) -> str | None:
    """The nuScenes attribute of an object of ``kind`` (None for kinds without attributes)."""
    if kind in world.VEHICLE_KINDS:
        return "vehicle.moving" if moving else "vehicle.parked"
    if kind in world.CYCLE_KINDS:
        return "cycle.with_rider" if moving else "cycle.without_rider"
    if kind == world.KIND_PEDESTRIAN:
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return None


class _SceneWriter:
    """One scene's tables and files: the log, scene, samples and calibration when made, then :meth:`lidar`,
    :meth:`cameras` and :meth:`annotations` in that order (the scene's random stream is drawn in it)."""

    def __init__(self, opt: SynthOptions, idx: int, name: str):
        self.opt, self.idx, self.name, self.S = opt, idx, name, opt.seed
        self.rig = rig.get_rig(opt.rig)
        self.channels = tuple(self.rig.cameras) + (LIDAR_CHANNEL,)
        self.scene, self.rng = world_scene(opt, idx)
        self.root = Path(opt.out)
        self.rows = {k: [] for k in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                                     "instance", "sample_annotation")}
        self.location = LOCATIONS[idx % len(LOCATIONS)]
        self.t0 = BASE_TIMESTAMP_US + idx * SCENE_SPACING_US
        self.gt_dir = synth_gt.gt_root(self.root)
        self.blank = placeholder_files(self.root, opt.width, opt.height) if opt.placeholder else None
        self.made_dirs: set = set()
        self._log_and_samples()
        self._calibration()

    def _log_and_samples(self) -> None:
        opt, idx, S, rows = self.opt, self.idx, self.S, self.rows
        date = "2018-07-%02d" % (1 + idx % 28)
        loc = self.location
        self.logfile = f"n015-{date}-11-22-45+0800" if loc.startswith("singapore") else f"n008-{date}-15-16-36-0400"
        log_tok = token(S, "log", idx)
        rows["log"].append({"token": log_tok, "logfile": self.logfile, "vehicle": self.logfile[:4],
                            "date_captured": date, "location": loc})
        scene_tok = token(S, "scene", idx)
        self.n_samples = n = max(2, int(round(opt.seconds * self.rig.keyframe_hz)))
        self.ticks_per_sample = rig.LIDAR_HZ // self.rig.keyframe_hz
        self.n_ticks = self.ticks_per_sample * (n - 1) + 1
        self.sample_toks = toks = [token(S, "sample", idx, m) for m in range(n)]
        self.sample_ts = [self.t0 + m * self.ticks_per_sample * rig.LIDAR_PERIOD_US for m in range(n)]
        for m in range(n):
            rows["sample"].append({"token": toks[m], "timestamp": self.stamp(self.sample_ts[m]), "scene_token": scene_tok,
                                   "prev": toks[m - 1] if m > 0 else "", "next": toks[m + 1] if m + 1 < n else ""})
        rows["scene"].append({"token": scene_tok, "name": self.name, "description": "visionpad synthetic street",
                              "log_token": log_tok, "nbr_samples": n,
                              "first_sample_token": toks[0], "last_sample_token": toks[-1]})

    def _calibration(self) -> None:
        S, idx = self.S, self.idx
        sensor_tok = {ch: token(S, "sensor", ch) for ch in self.channels}
        self.calib = {}
        for ch in self.channels:
            T, K = _calibration(self.rng, ch, self.rig)
            if ch != LIDAR_CHANNEL:
                K = self.rig.intrinsics(ch, self.opt.width, self.opt.height)
            cs_tok = token(S, "calibrated_sensor", idx, ch)
            rec = _pose_record(cs_tok, T)
            rec["sensor_token"] = sensor_tok[ch]
            rec["camera_intrinsic"] = [] if ch == LIDAR_CHANNEL else [[float(x) for x in r] for r in K]
            self.rows["calibrated_sensor"].append(rec)
            self.calib[ch] = (cs_tok, T, K)

    def stamp(self, ts: int):
        """A timestamp as the rig's tables write it: integer microseconds, or (float_timestamps) float microseconds
        with a fraction, as Lyft's tables have them (a deterministic fraction of the integer value)."""
        return ts + (ts % 997) / 1000.0 + 0.0005 if self.rig.float_timestamps else ts

    def sample_for_tick(self, tick: int) -> str:
        return self.sample_toks[min(self.n_samples - 1, -(-tick // self.ticks_per_sample))]

    def write_sd(self, ch, frames, fileformat, w, h) -> tuple[list[str], list[dict]]:
        """(tokens, records) of one channel's sample_data; frames: list of (timestamp, tick, is_key, extension)."""
        toks = [token(self.S, "sample_data", self.idx, ch, ts) for ts, *_ in frames]
        recs = []
        for i, (ts, tick, key, ext) in enumerate(frames):
            folder = "samples" if key else "sweeps"
            recs.append({
                "token": toks[i], "sample_token": self.sample_for_tick(tick), "ego_pose_token": toks[i],
                "calibrated_sensor_token": self.calib[ch][0],
                "filename": f"{folder}/{ch}/{self.logfile}__{ch}__{ts}{ext}", "fileformat": fileformat,
                "width": w, "height": h, "timestamp": self.stamp(ts), "is_key_frame": bool(key),
                "prev": toks[i - 1] if i > 0 else "", "next": toks[i + 1] if i + 1 < len(frames) else ""})
        self.rows["sample_data"] += recs
        return toks, recs

    def blob_path(self, rec) -> Path:
        p = self.root / rec["filename"]
        if p.parent not in self.made_dirs:
            p.parent.mkdir(parents=True, exist_ok=True)
            self.made_dirs.add(p.parent)
        return p

    def lidar(self) -> None:
        """LIDAR_TOP at 20 Hz, a key frame every 10th tick; the key frames' occupancy ground truth."""
        scene, t0, tps = self.scene, self.t0, self.ticks_per_sample
        frames = [(t0 + k * rig.LIDAR_PERIOD_US, k, k % tps == 0, ".pcd.bin") for k in range(self.n_ticks)]
        toks, recs = self.write_sd(LIDAR_CHANNEL, frames, "pcd", 0, 0)
        self.key_hits = {}
        lidar_T, lidar_q = _ego_poses(scene, [(ts - t0) / 1e6 for ts, *_ in frames])
        for tok_, (ts, k, key, _), rec, T_ge, q in zip(toks, frames, recs, lidar_T, lidar_q):
            tsec = (ts - t0) / 1e6
            self.rows["ego_pose"].append(_ego_record(tok_, T_ge, q, self.stamp(ts)))
            if self.blank:
                _link(self.blank[".pcd.bin"], self.blob_path(rec))
                if key:
                    self.key_hits[k // tps] = np.full(len(scene.kind), PLACEHOLDER_LIDAR_PTS)
                continue
            pts, hit = _render_lidar(scene, tsec, T_ge @ self.calib[LIDAR_CHANNEL][1])
            self.blob_path(rec).write_bytes(pts.tobytes())
            if key:
                self.key_hits[k // tps] = np.bincount(hit[hit >= 0], minlength=len(scene.kind))
                self._occupancy(scene, tsec, T_ge, self.sample_for_tick(k))

    def _occupancy(self, scene, tsec: float, T_ge: np.ndarray, sample_tok: str) -> None:
        opt = self.opt
        labels, vel = raycast.occupancy(scene, tsec, T_ge, opt.occ_min, opt.occ_max, opt.occ_voxel)
        with open(self.gt_dir / "occupancy" / f"{sample_tok}.npz", "wb") as f:
            np.savez_compressed(f, labels=labels, velocity=vel.astype(np.float16), grid_min=np.array(opt.occ_min),
                                grid_max=np.array(opt.occ_max), voxel_size=np.array(opt.occ_voxel), T_global_ego=T_ge)
        if opt.occ3d:
            write_labels(labels_path(self.root / "gts", self.name, sample_tok),
                         occ3d_labels(scene, tsec, T_ge, self.calib, opt))

    def cameras(self) -> None:
        """Cameras at the rig's rate on the 50 ms lidar grid (nuScenes: 12 Hz), per-camera trigger offsets, dropped
        sweeps."""
        opt, t0, rng, the_rig = self.opt, self.t0, self.rng, self.rig
        per_key = the_rig.camera_hz // the_rig.keyframe_hz
        ext = "." + the_rig.fileformat
        for ch, cam in the_rig.cameras.items():
            offset_us = int(round(cam.offset_ms * 1000))
            frames = []
            for i in range(per_key * (self.n_samples - 1) + 1):
                key = i % per_key == 0
                if not key and rng.random() < opt.drop_prob:
                    continue
                tick = the_rig.camera_tick(i)
                jitter = int(rng.integers(-TRIGGER_JITTER_US, TRIGGER_JITTER_US + 1))
                frames.append((t0 + tick * rig.LIDAR_PERIOD_US + offset_us + jitter, tick, key, ext))
            w, h = the_rig.image_size(ch, opt.width, opt.height)
            toks, recs = self.write_sd(ch, frames, the_rig.fileformat, w, h)
            _, T_ec, K = self.calib[ch]
            cam_T, cam_q = _ego_poses(self.scene, [(ts - t0) / 1e6 for ts, *_ in frames])
            blank = self.blank if not self.blank or (w, h) == (opt.width, opt.height) else \
                placeholder_files(self.root, w, h)
            for tok_, (ts, _, _, _), rec, T_ge, q in zip(toks, frames, recs, cam_T, cam_q):
                self.rows["ego_pose"].append(_ego_record(tok_, T_ge, q, self.stamp(ts)))
                if blank and opt.placeholder_bytes == "real" and ext == ".jpg":
                    self.blob_path(rec).write_bytes(real_bytes.camera_file(tok_, w, h))
                    continue
                if blank:
                    _link(blank[ext], self.blob_path(rec))
                    continue
                jpg, depth, vel, obj = _render_camera(self.scene, (ts - t0) / 1e6, T_ge @ T_ec, K, opt, (w, h),
                                                      the_rig.fileformat)
                self.blob_path(rec).write_bytes(jpg)
                with open(self.gt_dir / "images" / f"{tok_}.npz", "wb") as f:
                    np.savez_compressed(f, depth=depth, velocity=vel, object=obj)

    def annotations(self) -> None:
        """Annotations at key frames, tracked per object (instances)."""
        scene, S, idx = self.scene, self.S, self.idx
        ann_by_obj: dict[int, list] = {}
        for m in range(self.n_samples):
            tsec = (self.sample_ts[m] - self.t0) / 1e6
            ego_xy, _ = scene.ego_pose(tsec)
            ctr = scene.centers(tsec)
            for j in range(len(scene.kind)):
                cat = world.KIND_CATEGORY[int(scene.kind[j])]
                if cat is None or np.linalg.norm(ctr[j, :2] - ego_xy) > ANNOTATION_RANGE_M:
                    continue
                ann_by_obj.setdefault(j, []).append((m, ctr[j]))
        attr_tok = {a: token(S, "attribute", a) for a in ATTRIBUTES}
        for j, anns in ann_by_obj.items():
            inst_tok = token(S, "instance", idx, j)
            toks = [token(S, "sample_annotation", idx, j, m) for m, _ in anns]
            kind = int(scene.kind[j])
            attr = _attribute(kind, np.linalg.norm(scene.velocity[j]) > MOVING_SPEED_MPS)
            for i, (m, c) in enumerate(anns):
                self.rows["sample_annotation"].append({
                    "token": toks[i], "sample_token": self.sample_toks[m], "instance_token": inst_tok,
                    "visibility_token": "4", "attribute_tokens": [attr_tok[attr]] if attr else [],
                    "translation": [float(x) for x in c], "size": [float(x) for x in scene.size_wlh[j]],
                    "rotation": yaw_quat(float(scene.yaw[j])), "prev": toks[i - 1] if i > 0 else "",
                    "next": toks[i + 1] if i + 1 < len(anns) else "",
                    "num_lidar_pts": int(self.key_hits[m][j]), "num_radar_pts": 0})
            self.rows["instance"].append({
                "token": inst_tok, "category_token": token(S, "category", world.KIND_CATEGORY[kind]),
                "nbr_annotations": len(anns), "first_annotation_token": toks[0], "last_annotation_token": toks[-1]})


def _build_scene(args):
    """Generate one scene: write its blobs and ground truth, return its table rows and its street map."""
    opt, idx, name = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    w = _SceneWriter(opt, idx, name)
    w.lidar()
    w.cameras()
    w.annotations()
    street = street_map.empty_map()
    street_map.add_scene(street, w.scene.layout, lambda *parts: token(opt.seed, "map", idx, *parts))
    return w.rows, (w.location, street)


def generate(opt: SynthOptions, progress=None) -> Path:
    """Write the world; returns the dataroot (with ``rig="t4"``: the collection folder of one T4-layout dataroot per
    scene, ``synth.t4``). ``progress`` is called once per finished scene."""
    if opt.rig == "t4":
        return _generate_t4(opt, progress)
    return _write_world(opt, progress)


def _write_world(opt: SynthOptions, progress=None) -> Path:
    """The world in nuScenes' layout under ``opt.out`` (``generate``)."""
    root = Path(opt.out)
    if opt.placeholder_bytes not in PLACEHOLDER_BYTES:
        raise ValueError(f"placeholder_bytes must be one of {', '.join(PLACEHOLDER_BYTES)}, got {opt.placeholder_bytes!r}")
    if opt.scene_offset and not opt.version.endswith("trainval"):
        raise ValueError(f"scene_offset needs a v1.0-trainval world (the devkit's train names), got {opt.version}")
    names = (offset_scene_names(opt.scenes, opt.scene_offset) if opt.scene_offset else
             scene_names(opt.scenes, opt.version, opt.val_fraction))
    if len(names) < opt.scenes:
        raise ValueError(f"at most {len(names)} scenes (official scene names) are available, got {opt.scenes}")
    for d in (synth_gt.images_dir(root), synth_gt.gt_root(root) / "occupancy", root / "maps" / "expansion",
              root / opt.version):
        d.mkdir(parents=True, exist_ok=True)
    S = opt.seed
    jobs = [(opt, opt.scene_offset + i, n) for i, n in enumerate(names)]
    tables = {k: [] for k in ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                              "instance", "sample_annotation")}
    maps: dict[str, dict] = {}

    def collect(result):
        rows, (location, street) = result
        for k, v in rows.items():
            tables[k].extend(v)
        street_map.merge_map(maps.setdefault(location, street_map.empty_map()), street)
        if progress:
            progress()

    if opt.workers > 1:
        with ProcessPoolExecutor(opt.workers) as ex:
            for result in ex.map(_build_scene, jobs):
                collect(result)
    else:
        for job in jobs:
            collect(_build_scene(job))
    tables["category"] = [{"token": token(S, "category", c), "name": c, "description": c, "index": i}
                          for i, c in enumerate(CATEGORIES)]
    tables["attribute"] = [{"token": token(S, "attribute", a), "name": a, "description": a} for a in ATTRIBUTES]
    tables["visibility"] = [{"token": t, "level": lv, "description": f"visibility of whole object is {lv}"}
                            for t, lv in VISIBILITY]
    tables["sensor"] = [{"token": token(S, "sensor", ch), "channel": ch,
                         "modality": "lidar" if ch == LIDAR_CHANNEL else "camera"}
                        for ch in tuple(rig.get_rig(opt.rig).cameras) + (LIDAR_CHANNEL,)]
    mask = np.zeros((64, 64), np.uint8)
    mask[:, 24:40] = 255
    png = cv2.imencode(".png", mask)[1].tobytes()
    map_fn = f"maps/{hashlib.md5(png).hexdigest()}.png"
    atomic_write_bytes(root / map_fn, png)
    tables["map"] = [{"token": token(S, "map", 0), "log_tokens": [l["token"] for l in tables["log"]],
                      "category": "semantic_prior", "filename": map_fn}]
    if opt.map_expansion:
        for location, js in maps.items():
            street_map.finish_map(js, MAP_ORIGIN_M)
            atomic_write_json(root / "maps" / "expansion" / f"{location}.json", js, indent=None)
    for name, rows in tables.items():
        atomic_write_json(root / opt.version / f"{name}.json", rows, indent=None)
    if opt.version not in SPLITS_OF_VERSION:  # the devkit has no split of another version: the dataroot names its own
        atomic_write_json(root / opt.version / "splits.json", own_splits(names, opt.val_fraction))
    atomic_write_json(synth_gt.readme_path(root),
                      {"about": "VisionPAD synthetic-world ground truth (not part of nuScenes)",
                       "world_version": WORLD_VERSION, "files": GT_README, "options": asdict(opt)})
    logger.info("wrote %d scenes, %d sample_data to %s", len(names), len(tables["sample_data"]), root)
    return root


def _generate_t4(opt: SynthOptions, progress=None) -> Path:
    """The world written in nuScenes' layout beside the collection, then split into T4 datasets (``synth.t4``)."""
    import shutil

    from visionpad.synth.t4 import to_t4

    out = Path(opt.out)
    staging = out / ".nuscenes-layout"
    if staging.exists():
        shutil.rmtree(staging)
    _write_world(replace(opt, out=str(staging), occ3d=False, map_expansion=False), progress)
    roots = to_t4(staging, out, opt.version)
    shutil.rmtree(staging)
    logger.info("wrote %d T4-layout datasets under %s", len(roots), out)
    return out
