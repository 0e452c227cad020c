"""The extra fields of a sample, each one small piece that ``AdjacentFrameDataset(fields=...)`` composes.

A field may need the key frame's row of the key-frame table (``needs_keyframe``: LiDAR points, boxes, labels),
may serve only some samples (``select``: occupancy keeps the labelled key frames), and adds its entries to a
sample (``add``) from the *augmented* current frame and key frame (``augment.apply_augment`` has moved the LiDAR
poses and put the boxes into the reference ego frame). A downstream task's data is one more field.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pyarrow.compute as pc
import torch

from visionpad.geometry.camera import scale_K
from visionpad.geometry.lidar import LIDAR_DEPTH_MAX_M, LIDAR_DEPTH_MIN_M, T_cam_lidar, lidar_depth_map
from visionpad.geometry.poses import invert_rigid_np
from visionpad.map.classes import CONTOUR_RULE
from visionpad.occupancy.labels import decode_labels

logger = logging.getLogger(__name__)


class SampleField:
    """What a field contributes; subclasses set ``name`` and override what they need."""

    name = ""
    needs_keyframe = True

    def select(self, src, samples: np.ndarray) -> tuple[np.ndarray | None, dict]:
        """(bool [S] of the samples this field can serve, or None for all; facts for the dataset's
        ``field_info[name]``). ``samples`` are the current frames' rows [S, V]."""
        return None, {}

    def add(self, out: dict, cur: dict, kf: dict | None, where: str) -> None:
        """Add this field's entries to the sample ``out``; ``kf`` is None on a sweep anchor; ``where`` names the
        sample in error messages."""
        raise NotImplementedError


@dataclass(frozen=True)
class LidarPoints(SampleField):
    """``lidar_points [M,5]`` (LIDAR_TOP frame: x, y, z, intensity, ring), ``T_ego_lidar`` [4,4] (augmented ego
    frame), ``T_global_ego_lidar`` [4,4] float64: key frames only."""

    name = "lidar"

    def add(self, out, cur, kf, where):
        if kf is None:
            return
        out["lidar_points"] = torch.from_numpy(np.frombuffer(kf["points"], np.float32).reshape(-1, 5).copy())
        out["T_ego_lidar"] = torch.from_numpy(kf["T_ego_lidar"].astype(np.float32))
        out["T_global_ego_lidar"] = torch.from_numpy(kf["T_global_ego_lidar"])


@dataclass(frozen=True)
class Boxes(SampleField):
    """``boxes``: the key frame's annotations in the reference ego frame (``augment``: centre, size_wlh, yaw,
    velocity, category, instance, num_lidar_pts; -1 points = unknown, as Lyft's tables write it). ``class_map``:
    (category, detection class or None) pairs (``visionpad.detection.class_map``): a listed category is renamed to
    its class ("" where it is left out), so that the detector's targets and pictures see the mapped classes."""

    class_map: tuple = ()
    name = "boxes"

    def add(self, out, cur, kf, where):
        if kf is None:
            return
        boxes = kf["boxes_ego"]
        if self.class_map:
            m = dict(self.class_map)
            boxes = {**boxes, "category": [m[c] or "" if c in m else c for c in boxes["category"]]}
        out["boxes"] = boxes


@dataclass(frozen=True)
class Occupancy(SampleField):
    """``occupancy``: the key frame's Occ3D labels (``semantics [200,200,16]`` uint8, ``mask_camera``, ``mask_lidar``
    bool, on their own grid in the un-augmented LIDAR_TOP ego frame) and ``T_ref_occ [4,4]`` mapping that grid's
    frame into the augmented reference ego frame. Samples without labels are left out; ``field_info["occupancy"]
    ["class_counts"]`` sums the camera-visible voxels per class over the samples kept (for class weights)."""

    name = "occupancy"

    def select(self, src, samples):
        counts = {}
        for s in range(len(src.shards)):
            t = src.keyframe_table(s)
            n = pc.binary_length(t.column("occ_labels")).to_numpy(zero_copy_only=False)
            for tok, k, c in zip(t.column("sample_token").to_pylist(), n, t.column("occ_class_counts").to_pylist()):
                if k > 0:
                    counts[tok] = np.asarray(c, np.int64)
        src.drop_handles()  # reopened lazily per worker
        m = src.meta
        has = np.array([str(m.sample[r]) in counts and bool(m.is_key_frame[r]) for r in samples[:, 0]], bool)
        if not has.any():
            raise ValueError(f"{src.source}: no key frame with Occ3D labels among the selected scenes "
                             "(were the shards prepared with --occ-root?)")
        if not has.all():
            logger.info("occupancy: %d of %d samples have no Occ3D labels and are left out", int((~has).sum()), len(has))
        return has, {"class_counts": np.sum([counts[str(m.sample[r])] for r in samples[has, 0]], axis=0)}

    def add(self, out, cur, kf, where):
        lab = decode_labels(kf["occ_labels"], f"{where} occ_labels")
        out["occupancy"] = {"semantics": torch.from_numpy(lab.semantics), "mask_camera": torch.from_numpy(lab.mask_camera),
                            "mask_lidar": torch.from_numpy(lab.mask_lidar)}
        T_global_occ = np.asarray(kf["lidar_T_global_ego"]).reshape(4, 4)
        out["T_ref_occ"] = torch.from_numpy((invert_rigid_np(cur["T_global_ego"][0]) @ T_global_occ).astype(np.float32))


@dataclass(frozen=True)
class LidarDepth(SampleField):
    """``lidar_depth [V,H,W]`` float32 at ``size`` = (W, H) (0 = no point): the key frame's LIDAR_TOP points through
    each image's own ego pose into each camera (``geometry.lidar``: nearest point per pixel, 1-64 m), for the C+L
    pre-training term; all zeros on a sweep anchor (no LiDAR sweep at that time)."""

    size: tuple
    name = "lidar_depth"

    def add(self, out, cur, kf, where):
        W, H = self.size
        imgs = cur["images"]
        d = np.zeros((len(imgs), H, W), np.float32)
        if kf is not None:
            pts = np.frombuffer(kf["points"], np.float32).reshape(-1, 5)
            Tgl, Tel = np.asarray(kf["T_global_ego_lidar"], np.float64), np.asarray(kf["T_ego_lidar"], np.float64)
            for v, img in enumerate(imgs):
                h0, w0 = img.shape[:2]
                K = scale_K(cur["K"][v], W / w0, H / h0)  # as the model resizes its render targets (resize_images)
                T = T_cam_lidar(cur["T_global_ego"][v], cur["T_ego_cam"][v], Tgl, Tel)
                d[v] = lidar_depth_map(pts, T, K, W, H, LIDAR_DEPTH_MIN_M, LIDAR_DEPTH_MAX_M)
        out["lidar_depth"] = torch.from_numpy(d)


def map_elements(row_elements) -> list:
    """The key-frame table's ``map_elements`` (a list of {layer, token, rings}) as ``map.raster.MapElement`` items."""
    from visionpad.map.raster import MapElement

    return [MapElement(e["layer"], e["token"], tuple(np.asarray(r, np.float64).reshape(-1, 2) for r in e["rings"]))
            for e in row_elements]


@dataclass(frozen=True)
class MapLayers(SampleField):
    """``map``: the key frame's map layers rasterised on ``canvas`` (``visionpad.map.canvas``) in the augmented
    reference ego frame, after the BEV augmentation (the stored vectors are moved, then drawn, so rotations and flips
    are exact): ``masks`` uint8 [K, X, Y] (``map.classes.MAP_CLASSES``), ``uniad_things`` uint8 [3, X, Y] (UniAD's
    thing classes after its overlap filter), ``in_grid`` bool [X, Y] (cells whose centre lies inside the model's grid
    ``grid_min``/``grid_max``); ``T_ref_mapref`` [4, 4] maps the stored vectors' frame into the reference frame.
    Key frames without map vectors are left out; none at all is an error naming the missing map files."""

    canvas: object          # visionpad.map.canvas.Canvas
    grid_min: tuple
    grid_max: tuple
    rule: str = "published"  # visionpad.map.targets.MASK_RULES
    name = "map"

    def select(self, src, samples):
        info = src.index.map
        if info is not None and self.canvas.reach_m > info.patch_half_m + 1e-6:
            raise ValueError(f"{src.source}: the map canvas reaches {self.canvas.reach_m:.1f} m from the ego, the "
                             f"shards store map patches of +-{info.patch_half_m:g} m")
        mapped = set()
        for s in range(len(src.shards)):
            t = src.keyframe_table(s)
            for tok, loc in zip(t.column("sample_token").to_pylist(), t.column("map_location").to_pylist()):
                if loc:
                    mapped.add(tok)
        src.drop_handles()
        m = src.meta
        has = np.array([str(m.sample[r]) in mapped and bool(m.is_key_frame[r]) for r in samples[:, 0]], bool)
        if not has.any():
            missing = ", ".join(info.missing) if info is not None and info.missing else "maps/expansion/<location>.json"
            raise ValueError(f"{src.source}: no key frame among the selected scenes has map vectors (missing map "
                             f"expansion file: {missing}); add it to the dataroot and run visionpad prep again")
        if not has.all():
            logger.info("map: %d of %d samples have no map vectors and are left out", int((~has).sum()), len(has))
        if self.rule == "published" and info is not None and info.contour != CONTOUR_RULE:
            logger.warning("%s: prepared before UniAD's contours were stored as UniAD builds them; its contour class "
                           "is drawn from the earlier ones (close, not cell for cell); run visionpad prep again for "
                           "UniAD's exact masks", src.source)
        return has, {}

    def add(self, out, cur, kf, where):
        from visionpad.map.raster import transform_elements
        from visionpad.map.targets import sample_targets

        T = invert_rigid_np(cur["T_global_ego"][0]) @ np.asarray(kf["map_T_global_ref"], np.float64).reshape(4, 4)
        els = transform_elements(map_elements(kf["map_elements"]), T)
        masks, things = sample_targets(els, self.canvas, self.rule)
        out["map"] = {"masks": torch.from_numpy(masks), "uniad_things": torch.from_numpy(things),
                      "in_grid": torch.from_numpy(self.canvas.inside(self.grid_min, self.grid_max))}
        out["T_ref_mapref"] = torch.from_numpy(T.astype(np.float32))
