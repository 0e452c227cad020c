"""A scene of a shard folder as Rerun entities, in the global frame (z up):

* ``world/cameras/<CH>``: the camera's pose (``T_global_ego @ T_ego_cam`` of that image's own rows) and its pinhole
  (the stored JPEG's K and size, camera axes right-down-forward), with ``image`` the JPEG bytes as stored;
* ``world/ego``: the key frame's reference pose (its first camera's ego pose, the frame the model predicts in);
  ``world/ego_trajectory``: those poses' positions as one line (static);
* ``world/lidar``: the key frame's LiDAR pose and its points in that frame (coloured by height);
* ``world/boxes``: the annotated boxes (global frame) labelled with their categories;
* ``world/map/<layer>``: the map expansion's elements around the key frame, in the ground plane of
  ``map_T_global_ref``.

Timelines: ``time`` (every image at its own timestamp, key frames and sweeps) and ``keyframe`` (the key frame's
index in the scene, on what belongs to a key frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from visionpad.map.classes import LINE_KINDS, MAP_COLOURS

from ...datasets.source import ShardSource

LIDAR_RADIUS_M = 0.04          # point size in the viewer: small enough that a 32-beam ring stays readable
LIDAR_HEIGHT_RANGE_M = (-2.0, 4.0)  # the colour ramp of LiDAR heights (lidar frame z): ground to the top of a bus
MAP_LAYER_COLOURS = {**MAP_COLOURS, "road_segment": (200, 200, 200), "lane": (150, 150, 150),
                     "road_divider": MAP_COLOURS["divider"], "lane_divider": (255, 200, 0)}
CAM_COLUMNS = ["token", "channel", "timestamp_us", "is_key_frame", "sample_token", "K", "T_ego_cam", "T_global_ego",
               "width", "height"]
KF_COLUMNS = ["sample_token", "timestamp_us", "cam_tokens", "lidar_token", "lidar_T_ego_lidar", "lidar_T_global_ego",
              "num_points", "points", "boxes", "map_location", "map_T_global_ref", "map_elements"]


class ViewError(ValueError):
    """Bad input to ``visionpad view`` (one line, naming what was expected)."""


@dataclass
class Scene:
    """One scene's rows: camera images in time order (``cams``, with the row of each image in its shard) and key
    frames in time order."""

    name: str
    shard: int
    cams: list            # dicts of CAM_COLUMNS + "row"
    keyframes: list       # dicts of KF_COLUMNS

    def keyframe_index(self) -> dict:
        """sample token -> (index in the scene, timestamp_us)."""
        return {k["sample_token"]: (i, k["timestamp_us"]) for i, k in enumerate(self.keyframes)}

    def reference_pose(self, kf: dict) -> np.ndarray:
        """T_global_ref [4, 4] of a key frame: its first camera's ego pose."""
        first = kf["cam_tokens"][0] if kf["cam_tokens"] else None
        row = next((c for c in self.cams if c["token"] == first), None)
        return mat(row["T_global_ego"], 4) if row is not None else mat(kf["lidar_T_global_ego"], 4)


def entity_part(name: str) -> str:
    """A name from the shards as one entity path part (a '/' in it never makes a deeper entity)."""
    return _rr().escape_entity_path_part(name)


def mat(values, n: int) -> np.ndarray:
    return np.asarray(values, np.float64).reshape(n, n)


def scene_names(src: ShardSource) -> list[str]:
    return [n for sh in src.shards for n in sh.scene_names]


def load_scene(src: ShardSource, name: str) -> Scene:
    """The rows of scene ``name`` (ValueError naming the folder's scenes when it has no such scene)."""
    shard = next((i for i, sh in enumerate(src.shards) if name in sh.scene_names), None)
    if shard is None:
        names = scene_names(src)
        raise ViewError(f"{src.source}: no scene {name!r} (it has {len(names)}: {', '.join(names[:12])}"
                         f"{', ...' if len(names) > 12 else ''})")
    r, _ = src.reader(shard, "cams")
    t = r.read_all().select(["scene_name", *CAM_COLUMNS])
    t = t.append_column("row", pa.array(np.arange(t.num_rows)))
    t = t.filter(pc.equal(t.column("scene_name"), name)).drop_columns(["scene_name"])
    t = t.sort_by([("timestamp_us", "ascending"), ("channel", "ascending")])
    k = src.keyframe_table(shard)
    k = k.filter(pc.equal(k.column("scene_name"), name)).select(KF_COLUMNS).sort_by("timestamp_us")
    return Scene(name, shard, t.to_pylist(), k.to_pylist())


def _rr():
    try:
        import rerun as rr
    except ImportError:
        raise ViewError("visionpad view needs rerun-sdk: pip install 'visionpad[view]' (or pip install "
                        "'rerun-sdk>=0.47,<0.48')") from None
    return rr


def set_time(rec, timestamp_us: int, keyframe: int | None) -> None:
    """What is logged next is at ``timestamp_us`` on ``time`` and, for a key frame's data, at its index on
    ``keyframe`` (sweeps are off that timeline)."""
    rec.set_time("time", timestamp=np.datetime64(int(timestamp_us), "us"))
    if keyframe is None:
        rec.disable_timeline("keyframe")
    else:
        rec.set_time("keyframe", sequence=int(keyframe))


def transform(T: np.ndarray):
    rr = _rr()
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def height_colours(z: np.ndarray) -> np.ndarray:
    """uint8 [N, 3]: blue (low) to red (high) over LIDAR_HEIGHT_RANGE_M."""
    lo, hi = LIDAR_HEIGHT_RANGE_M
    s = np.clip((z - lo) / (hi - lo), 0.0, 1.0)
    return np.stack([255 * s, 255 * (1 - np.abs(2 * s - 1)), 255 * (1 - s)], -1).astype(np.uint8)


def log_static(rec, scene: Scene) -> None:
    rr = _rr()
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    path = np.array([scene.reference_pose(k)[:3, 3] for k in scene.keyframes])
    if len(path):
        rec.log("world/ego_trajectory", rr.LineStrips3D([path], colors=[(255, 255, 255)]), static=True)


def log_camera(rec, src: ShardSource, scene: Scene, c: dict, entity: str) -> None:
    """One image with its pose and pinhole at its own time."""
    rr = _rr()
    K = mat(c["K"], 3)
    rec.log(entity, transform(mat(c["T_global_ego"], 4) @ mat(c["T_ego_cam"], 4)))
    rec.log(entity, rr.Pinhole(image_from_camera=K, resolution=[c["width"], c["height"]],
                               camera_xyz=rr.ViewCoordinates.RDF))
    rec.log(f"{entity}/image", rr.EncodedImage(contents=src.jpeg(scene.shard, c["row"]).tobytes(),
                                               media_type="image/jpeg"))


def log_keyframe(rec, scene: Scene, kf: dict) -> None:
    """The key frame's ego pose, LiDAR, boxes and map."""
    rr = _rr()
    rec.log("world/ego", transform(scene.reference_pose(kf)))
    if kf["lidar_token"]:
        pts = np.frombuffer(kf["points"], "<f4").reshape(-1, 5)
        rec.log("world/lidar", transform(mat(kf["lidar_T_global_ego"], 4) @ mat(kf["lidar_T_ego_lidar"], 4)))
        rec.log("world/lidar", rr.Points3D(pts[:, :3], colors=height_colours(pts[:, 2]), radii=LIDAR_RADIUS_M))
    boxes = kf["boxes"]
    wlh = np.array([b["size_wlh"] for b in boxes], np.float64).reshape(-1, 3)
    rec.log("world/boxes", rr.Boxes3D(
        centers=np.array([b["center"] for b in boxes], np.float64).reshape(-1, 3),
        half_sizes=wlh[:, [1, 0, 2]] / 2,   # nuScenes: width along y, length along x
        quaternions=[rr.Quaternion(xyzw=np.roll(b["rotation_wxyz"], -1)) for b in boxes],
        labels=[b["category"] for b in boxes]))
    if kf["map_location"]:
        log_map(rec, kf)


def log_map(rec, kf: dict) -> None:
    rr = _rr()
    rec.log("world/map", transform(mat(kf["map_T_global_ref"], 4)))
    layers: dict = {}
    for e in kf["map_elements"]:
        for i, ring in enumerate(e["rings"]):
            xy = np.asarray(ring, np.float32).reshape(-1, 2)
            if e["layer"] not in LINE_KINDS and len(xy):  # a polygon's rings are closed
                xy = np.vstack([xy, xy[:1]])
            layers.setdefault(e["layer"], []).append(np.c_[xy, np.zeros(len(xy), np.float32)])
    for layer, strips in sorted(layers.items()):
        colour = MAP_LAYER_COLOURS.get(layer, (255, 255, 255))
        rec.log(f"world/map/{entity_part(layer)}", rr.LineStrips3D(strips, colors=[colour]))
