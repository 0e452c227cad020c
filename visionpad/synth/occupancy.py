"""Occ3D-format ground truth of the synthetic world: semantics on the Occ3D grid, and the camera and
LiDAR visibility masks from the world's own ray caster.

* Semantics: a voxel takes the label of the box its centre lies in (buildings -> manmade, annotated
  objects -> their category's Occ3D class); the layer that holds the road plane (z = 0) is ground,
  labelled by its lateral distance from the street's centre line (driveable surface, sidewalk,
  terrain); everything else is free. The ground is a surface: the voxels under it are free (and never
  visible), unlike solid earth, so a label read off the height alone does not score.
* ``mask_camera`` (Occ3D's camera visibility, in its dense limit): a voxel is observed when some camera
  sees its centre, i.e. the centre projects into that camera's image and the ray from the camera centre
  to it meets no surface before it; an occupied voxel is also observed when the first surface on that
  ray lies inside the voxel itself (Occ3D: "the first occupied voxel along a ray is observed"). Occ3D
  casts one ray per pixel; casting one ray per voxel gives the set those rays converge to as the image
  resolution grows, without sampling gaps at range.
* ``mask_lidar``: the same from the LIDAR_TOP origin, for centres inside its elevation band and range.

Everything is at the key frame's time, from the key frame's ego pose (the LIDAR_TOP sweep's, the frame
of Occ3D's labels), with each sensor at its calibrated mounting.
"""

from __future__ import annotations

import numpy as np

from visionpad.occupancy import classes as oc
from visionpad.synth import raycast, rig, street_map, world

CAST_CHUNK_RAYS = 8192        # rays per ray-caster call (its memory is rays x boxes)
# a hit point lies "inside" its voxel within this slack (metres), for float round-off on the faces
INSIDE_SLACK_M = 1e-6


def kind_label(kind: int) -> int:
    cat = world.KIND_CATEGORY[kind]
    return oc.MANMADE if cat is None else oc.CATEGORY_TO_OCC3D[cat]


GROUND_LABEL = {street_map.ASPHALT: oc.DRIVEABLE_SURFACE, street_map.SIDEWALK: oc.SIDEWALK,
                street_map.TERRAIN: oc.TERRAIN}


def ground_label(scene: world.Scene, xy: np.ndarray) -> np.ndarray:  # [P, 2] global -> [P] uint8 Occ3D labels
    cls = scene.layout.ground_class(xy) if scene.layout is not None else np.full(len(xy), street_map.TERRAIN)
    out = np.full(cls.shape, oc.TERRAIN, np.uint8)
    for c, label in GROUND_LABEL.items():
        out[cls == c] = label
    return out


def semantics(scene: world.Scene, t: float, T_global_ego: np.ndarray) -> np.ndarray:
    """uint8 [200, 200, 16] Occ3D labels of the grid in the ego frame ``T_global_ego`` at scene time t."""
    X, Y, Z = oc.OCC3D_DIMS
    v = oc.OCC3D_VOXEL_M
    lo = np.asarray(oc.OCC3D_GRID_MIN)
    ctr = oc.occ3d_voxel_centres()
    glob_z = ctr[..., 2] + T_global_ego[2, 3]  # the ego frames here are level (yaw-only poses)
    sem = np.full(oc.OCC3D_DIMS, oc.FREE, np.uint8)
    layer = np.nonzero(np.abs(glob_z[0, 0]) <= v / 2)[0]
    if len(layer):
        g = ctr[:, :, layer[0], :2].reshape(-1, 2) @ T_global_ego[:2, :2].T + T_global_ego[:2, 3]
        sem[:, :, layer[0]] = ground_label(scene, g).reshape(X, Y)
    # boxes in the ego frame; each tested only on the block of voxels its bounding circle covers
    T_eg = np.linalg.inv(T_global_ego)
    centres = scene.centers(t) @ T_eg[:3, :3].T + T_eg[:3, 3]
    ego_yaw = np.arctan2(T_global_ego[1, 0], T_global_ego[0, 0])
    half = scene.size_wlh[:, [1, 0, 2]] / 2.0
    rad = np.linalg.norm(half[:, :2], axis=1)
    R = raycast.box_rotations(scene.yaw - ego_yaw)
    dims = np.array(oc.OCC3D_DIMS)
    for m in range(len(centres)):
        c = centres[m]
        i0 = np.clip(np.floor((c - [rad[m], rad[m], half[m, 2]] - lo) / v).astype(int), 0, dims)
        i1 = np.clip(np.ceil((c + [rad[m], rad[m], half[m, 2]] - lo) / v).astype(int) + 1, 0, dims)
        if np.any(i1 <= i0):
            continue
        block = ctr[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
        loc = (block - c) @ R[m]
        inside = np.all(np.abs(loc) <= half[m], axis=-1)
        sem[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]][inside] = kind_label(int(scene.kind[m]))
    return sem


def visible_from(scene: world.Scene, t: float, origin: np.ndarray, centres_g: np.ndarray, occupied: np.ndarray) -> np.ndarray:
    """bool [P]: the centre ``centres_g`` [P, 3] (global) is seen from ``origin`` [3]: the first surface on
    the ray to it lies at or beyond it, or (occupied voxels) inside its own voxel."""
    out = np.zeros(len(centres_g), bool)
    v = oc.OCC3D_VOXEL_M
    rel = centres_g - origin
    # rays in azimuth order, so that each chunk spans a narrow cone and the caster culls most boxes
    order = np.argsort(np.arctan2(rel[:, 1], rel[:, 0]), kind="stable")
    for a in range(0, len(order), CAST_CHUNK_RAYS):
        ids = order[a:a + CAST_CHUNK_RAYS]
        d = rel[ids]                         # the centre is at ray parameter s = 1
        n = d / np.linalg.norm(d, axis=1, keepdims=True)
        fwd = n.mean(0)
        fwd /= max(np.linalg.norm(fwd), 1e-12)
        cos_half = float(np.min(n @ fwd)) - 1e-9
        s, _, _, _ = raycast.cast(scene, t, origin, d, max_dist=float(np.linalg.norm(d, axis=1).max()) + 1.0,
                                forward=fwd, cos_half_fov=cos_half)
        seen = s >= 1.0
        occ = occupied[ids] & ~seen & np.isfinite(s)
        if occ.any():
            hit = origin + s[occ, None] * d[occ]
            seen[occ] = np.all(np.abs(hit - centres_g[ids][occ]) <= v / 2 + INSIDE_SLACK_M, axis=1)
        out[ids] = seen
    return out


def camera_mask(scene, t, T_global_ego, cameras, occupied) -> np.ndarray:
    """bool [200, 200, 16]; ``cameras``: (T_ego_cam [4, 4], K [3, 3], width, height) per camera."""
    ctr = oc.occ3d_voxel_centres().reshape(-1, 3)
    glob = ctr @ T_global_ego[:3, :3].T + T_global_ego[:3, 3]
    occ = occupied.reshape(-1)
    mask = np.zeros(len(ctr), bool)
    for T_ec, K, w, h in cameras:
        T_cg = np.linalg.inv(T_global_ego @ T_ec)
        pc = glob @ T_cg[:3, :3].T + T_cg[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * pc[:, 0] / z + K[0, 2]
            vv = K[1, 1] * pc[:, 1] / z + K[1, 2]
        # inside the image: pixel centres 0..w-1 cover [-0.5, w - 0.5] (OpenCV convention)
        cand = (z > 0) & (u >= -0.5) & (u <= w - 0.5) & (vv >= -0.5) & (vv <= h - 0.5) & ~mask
        idx = np.nonzero(cand)[0]
        if len(idx):
            o = (T_global_ego @ T_ec)[:3, 3]
            mask[idx] = visible_from(scene, t, o, glob[idx], occ[idx])
    return mask.reshape(oc.OCC3D_DIMS)


def lidar_mask(scene, t, T_global_ego, T_ego_lidar, occupied) -> np.ndarray:
    """bool [200, 200, 16]: centres inside the LIDAR_TOP's elevation band and range, seen from its origin."""
    ctr = oc.occ3d_voxel_centres().reshape(-1, 3)
    glob = ctr @ T_global_ego[:3, :3].T + T_global_ego[:3, 3]
    T_gl = T_global_ego @ T_ego_lidar
    o = T_gl[:3, 3]
    rel = glob - o
    dist = np.linalg.norm(rel, axis=1)
    el = np.degrees(np.arcsin(np.clip(rel @ T_gl[:3, 2] / np.maximum(dist, 1e-9), -1, 1)))
    step = np.diff(rig.LIDAR_ELEVATIONS_DEG).mean()
    cand = (el >= rig.LIDAR_ELEVATIONS_DEG[0] - step / 2) & (el <= rig.LIDAR_ELEVATIONS_DEG[-1] + step / 2) & \
        (dist <= rig.LIDAR_MAX_RANGE_M)
    mask = np.zeros(len(ctr), bool)
    idx = np.nonzero(cand)[0]
    mask[idx] = visible_from(scene, t, o, glob[idx], occupied.reshape(-1)[idx])
    return mask.reshape(oc.OCC3D_DIMS)
