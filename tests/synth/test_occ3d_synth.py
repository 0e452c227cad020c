"""The synthetic world's Occ3D ground truth: semantics, and camera/LiDAR visibility against the ray caster."""

import numpy as np
import pytest

from visionpad.geometry.poses import pose_matrix_np
from visionpad.occupancy import classes as oc
from visionpad.synth import occupancy as so
from visionpad.synth import raycast, rig, world


def _rig(w=64, h=36):
    cams = []
    for ch in rig.CAMERAS:
        _, _, _, t, q, _ = rig.CAMERAS[ch]
        cams.append((pose_matrix_np(t, q), rig.intrinsics(ch, w, h), w, h))
    return cams, pose_matrix_np(rig.LIDAR_TRANSLATION, rig.LIDAR_ROTATION)


def _one_building():
    """The ego at the origin, standing on a straight street along x; one building 18-22 m ahead, 10 m wide, 8 m
    tall."""
    from visionpad.synth import street_map as sm

    z3 = np.zeros((1, 3))
    street = sm.street_layout(sm.RoadFrame((0.0, 0.0), 0.0, np.inf), -100.0, 100.0, None)
    return world.Scene(0.0, 0.0, np.zeros(2), 0.0, np.array([[20.0, 0.0, 4.0]]), np.array([[10.0, 4.0, 8.0]]),
                       np.zeros(1), z3, np.array([world.KIND_BUILDING]), np.full((1, 3), 0.5), 0, 1, street)


def idx(x, y, z):  # the voxel whose centre is nearest (x, y, z)
    return tuple(int(round((v - lo) / oc.OCC3D_VOXEL_M - 0.5)) for v, lo in zip((x, y, z), oc.OCC3D_GRID_MIN))


def test_a_voxel_behind_a_building_is_masked_and_one_in_front_is_seen():
    sc, T = _one_building(), np.eye(4)
    cams, T_el = _rig()
    sem = so.semantics(sc, 0.0, T)
    occ = sem != oc.FREE
    cam = so.camera_mask(sc, 0.0, T, cams, occ)
    lid = so.lidar_mask(sc, 0.0, T, T_el, occ)
    front, behind, face, inner = idx(10.2, 0.2, 0.6), idx(30.2, 0.2, 0.6), idx(18.2, 0.2, 1.4), idx(20.2, 0.2, 1.4)
    assert sem[front] == oc.FREE and cam[front] and lid[front]
    assert sem[behind] == oc.FREE and not cam[behind] and not lid[behind]
    assert sem[face] == oc.MANMADE and cam[face]           # the first occupied voxel on the ray is observed
    assert sem[inner] == oc.MANMADE and not cam[inner]     # the building's inside is not
    # the ground is a surface: its layer is labelled (driveable under the ego's path), the layers below are free
    # and never seen
    k_ground = idx(0, 0, 0.0)[2]
    assert oc.OCC3D_GRID_MIN[2] + (k_ground + 0.5) * oc.OCC3D_VOXEL_M == pytest.approx(0.0)
    assert sem[idx(10.2, 0.2, 0.0)] == oc.DRIVEABLE_SURFACE and cam[idx(10.2, 0.2, 0.0)]
    assert sem[idx(10.2, 8.2, 0.0)] == oc.SIDEWALK and sem[idx(-30.2, 12.2, 0.0)] == oc.TERRAIN
    assert (sem[:, :, :k_ground] == oc.FREE).all() and not cam[:, :, :k_ground].any()


def _brute_visible(scene, t, origin, c, occupied):
    s, _, _, _ = raycast.cast(scene, t, origin, (c - origin)[None])
    if s[0] >= 1.0:
        return True
    hit = origin + s[0] * (c - origin)
    return bool(occupied and np.isfinite(s[0]) and np.all(np.abs(hit - c) <= oc.OCC3D_VOXEL_M / 2 + 1e-6))


def test_masks_match_one_ray_per_voxel_cast_without_culling():
    sc = world.make_scene(np.random.default_rng(4), 2.0, seed=4, all_classes=True)
    xy, yaw = sc.ego_pose(1.0)
    T = pose_matrix_np([xy[0], xy[1], 0.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    cams, T_el = _rig()
    sem = so.semantics(sc, 1.0, T)
    occ = sem != oc.FREE
    cam, lid = so.camera_mask(sc, 1.0, T, cams, occ), so.lidar_mask(sc, 1.0, T, T_el, occ)
    assert 0.05 < cam.mean() < 0.6 and 0.05 < lid.mean() < 0.6
    ctr = oc.occ3d_voxel_centres()
    rng = np.random.default_rng(0)
    # half of the probes where something is seen, half anywhere; occupied ones included
    seen = np.argwhere(cam)
    probes = [tuple(p) for p in seen[rng.choice(len(seen), 60)]] + \
        [tuple(p) for p in np.argwhere(occ)[rng.choice(int(occ.sum()), 40)]] + \
        [tuple(rng.integers(0, oc.OCC3D_DIMS)) for _ in range(60)]
    for p in probes:
        g = T[:3, :3] @ ctr[p] + T[:3, 3]
        want = False
        for T_ec, K, w, h in cams:
            T_gc = T @ T_ec
            pc = np.linalg.inv(T_gc) @ np.append(g, 1.0)
            if pc[2] <= 0:
                continue
            u, v = K[0, 0] * pc[0] / pc[2] + K[0, 2], K[1, 1] * pc[1] / pc[2] + K[1, 2]
            if -0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5 and _brute_visible(sc, 1.0, T_gc[:3, 3], g, occ[p]):
                want = True
                break
        assert cam[p] == want, p
        # semantics: the label of the box holding the centre (checked in the global frame), else ground/free
        R = raycast.box_rotations(sc.yaw)
        half = sc.size_wlh[:, [1, 0, 2]] / 2
        inside = [m for m in range(len(sc.kind)) if np.all(np.abs(R[m].T @ (g - sc.centers(1.0)[m])) <= half[m])]
        if inside:
            assert sem[p] == so.kind_label(int(sc.kind[inside[-1]])), p
        elif abs(g[2]) <= oc.OCC3D_VOXEL_M / 2:
            assert sem[p] in (oc.DRIVEABLE_SURFACE, oc.SIDEWALK, oc.TERRAIN)
        else:
            assert sem[p] == oc.FREE
