"""Augmented cameras still see known 3D points where the augmented images put them."""

import numpy as np
import pytest

from visionpad.datasets.augment import AugmentConfig, apply_augment
from visionpad.geometry.poses import invert_rigid_np, pose_matrix_np


def _frame(points_ego, W=96, H=64):
    K = np.array([[60.0, 0, 47.3], [0, 60.0, 31.6], [0, 0, 1]])
    T_ec = pose_matrix_np([1.5, 0.1, 1.6], [0.5, -0.5, 0.5, -0.5])  # forward-looking
    T_ge = pose_matrix_np([100.0, 50.0, 0.0], [np.cos(0.2), 0, 0, np.sin(0.2)])
    img = np.zeros((H, W, 3), np.uint8)
    uv = []
    for p in points_ego:
        pc = invert_rigid_np(T_ec) @ np.r_[p, 1.0]
        u, v = (K @ pc[:3])[:2] / pc[2]
        uv.append((u, v))
        ui, vi = int(round(u)), int(round(v))
        img[vi - 1:vi + 2, ui - 1:ui + 2] = 255  # 3x3 dot centred on the projection
    return {"images": [img], "K": K[None], "T_ego_cam": T_ec[None], "T_global_ego": T_ge[None],
            "timestamp_us": np.zeros(1, np.int64), "token": ["x"]}, uv


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_points_project_where_the_augmented_image_shows_them(seed):
    pts = [np.array([12.0, 1.0, 1.0]), np.array([9.0, -2.0, 0.5]), np.array([15.0, 3.0, 2.0])]
    cfg = AugmentConfig(out_size=(72, 40), scale_range=(1.0, 1.4), bev_rot_deg=20, bev_scale=(0.9, 1.1))
    rng = np.random.default_rng(seed)
    cur, uv0 = _frame(pts)
    cur, _, _, _ = apply_augment(cfg, cur, {}, None, rng)
    img = cur["images"][0].astype(float).sum(-1)
    # the same physical points in the augmented ego frame: p' = A p, with A = T_ego'_cam T_ego_cam^-1
    A = cur["T_ego_cam"][0] @ invert_rigid_np(_frame(pts)[0]["T_ego_cam"][0])
    found = 0
    for p in pts:
        pc = invert_rigid_np(cur["T_ego_cam"][0]) @ (A @ np.r_[p, 1.0])
        u, v = (cur["K"][0] @ pc[:3])[:2] / pc[2]
        if not (4.5 <= u < 67.5 and 4.5 <= v < 35.5):
            continue
        ui, vi = int(round(u)), int(round(v))
        win = img[vi - 4:vi + 5, ui - 4:ui + 5]
        yy, xx = np.mgrid[vi - 4:vi + 5, ui - 4:ui + 5]
        cu, cv = (win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()
        assert abs(cu - u) < 0.75 and abs(cv - v) < 0.75
        found += 1
    assert found >= 2
    # global geometry unchanged by the ego-frame change
    T0 = _frame(pts)[0]
    np.testing.assert_allclose(cur["T_global_ego"][0] @ cur["T_ego_cam"][0], T0["T_global_ego"][0] @ T0["T_ego_cam"][0],
                               atol=1e-9)


def test_masking_never_touches_images():
    cur, _ = _frame([np.array([10.0, 0, 1])])
    before = cur["images"][0].copy()
    _, _, _, mask = apply_augment(AugmentConfig(mask_ratio=0.3, mask_patch=32), cur, {}, None, np.random.default_rng(0))
    assert np.array_equal(cur["images"][0], before)
    assert mask.shape == (1, 1, 64, 96) and 0 < (mask == 0).mean() < 0.6


@pytest.mark.parametrize("flip", [False, True])
def test_bev_change_moves_boxes_and_lidar_with_the_ego_frame(flip):
    # the reference frame is the camera's ego pose (_frame: yaw 0.4 at (100, 50)); the lidar's ego pose
    # is another one (yaw 0.6, 0.24 m away), as the rig's trigger offsets make it
    T_ge = pose_matrix_np([100.2, 50.13, 0.0], [np.cos(0.3), 0, 0, np.sin(0.3)])
    T_el = pose_matrix_np([0.9, 0.0, 1.8], [np.cos(-np.pi / 4), 0, 0, np.sin(-np.pi / 4)])
    T_gr = pose_matrix_np([100.0, 50.0, 0.0], [np.cos(0.2), 0, 0, np.sin(0.2)])
    c_ego = np.array([10.0, -3.0, 0.8])  # in the reference frame
    c_glob = (T_gr @ np.r_[c_ego, 1.0])[:3]
    box = {"center": c_glob.tolist(), "size_wlh": [2.0, 4.5, 1.6], "rotation_wxyz": [np.cos(0.5), 0, 0, np.sin(0.5)],
           "velocity": [3.0, 1.0, 0.0], "category": "vehicle.car", "instance_token": "i", "num_lidar_pts": 5}
    kf = {"lidar_T_ego_lidar": T_el.reshape(-1).tolist(), "lidar_T_global_ego": T_ge.reshape(-1).tolist(), "boxes": [box]}
    cfg = AugmentConfig(bev_rot_deg=30, bev_scale=(1.0, 1.0) if flip else (0.9, 1.1), bev_flip=flip)
    cur, _ = _frame([np.array([10.0, 0, 1])])
    rng = np.random.default_rng(5 if not flip else 2)
    T_before = cur["T_ego_cam"][0].copy()
    cur, _, kf, _ = apply_augment(cfg, cur, {}, kf, rng)
    A = cur["T_ego_cam"][0] @ invert_rigid_np(T_before)
    np.testing.assert_allclose(kf["boxes_ego"]["center"][0], (A @ np.r_[c_ego, 1.0])[:3], atol=1e-4)
    np.testing.assert_allclose(kf["boxes_ego"]["velocity"][0], A[:3, :3] @ (invert_rigid_np(T_gr)[:3, :3] @ [3.0, 1.0, 0.0]),
                               atol=1e-5)
    # heading: the box's length axis (yaw 1.0 global, 0.6 in the reference frame of yaw 0.4) mapped by A
    h = A[:2, :2] @ np.array([np.cos(0.6), np.sin(0.6)])
    assert np.isclose(np.cos(kf["boxes_ego"]["yaw"][0]), h[0] / np.linalg.norm(h), atol=1e-5)
    assert np.isclose(np.sin(kf["boxes_ego"]["yaw"][0]), h[1] / np.linalg.norm(h), atol=1e-5)
    if flip:
        assert np.linalg.det(A[:3, :3]) < 0  # this seed mirrors exactly one axis
    np.testing.assert_allclose(kf["T_ego_lidar"], A @ T_el, atol=1e-12)
    # global geometry of the lidar is unchanged
    np.testing.assert_allclose(kf["T_global_ego_lidar"] @ kf["T_ego_lidar"], T_ge @ T_el, atol=1e-9)
