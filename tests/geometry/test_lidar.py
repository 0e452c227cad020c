"""LiDAR projection (the C+L depth targets and the depth evaluation's ground truth) against the devkit's own
``map_pointcloud_to_image`` on the synthetic world, and the C+L loss."""

import numpy as np
import pytest
import torch

from visionpad.config import make_config
from visionpad.datasets import AdjacentFrameDataset
from visionpad.geometry.lidar import LIDAR_DEPTH_MAX_M, LIDAR_DEPTH_MIN_M, T_cam_lidar, project_points
from visionpad.losses.pretrain import lidar_depth_loss


def _f64(t):
    return t.numpy().astype(np.float64)


def test_projection_and_depth_targets_match_the_devkit(shards, nusc, monkeypatch):
    import nuscenes.nuscenes as devkit

    W, H = 64, 36  # the stored image size: the devkit projects at full resolution
    # the devkit moves the points through the global frame in the file's float32 (coordinates of hundreds of metres:
    # ~1e-4 m of rounding); its own code is run on the same points held in float64
    load = devkit.LidarPointCloud.from_file

    def from_file_f64(path):
        pc = load(path)
        pc.points = pc.points.astype(np.float64)
        return pc

    monkeypatch.setattr(devkit.LidarPointCloud, "from_file", staticmethod(from_file_f64))
    ds = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), with_lidar=True, lidar_depth_size=(W, H))
    checked = 0
    for s in list(ds)[:3]:
        lidar_token = nusc.get("sample", s["sample_token"])["data"]["LIDAR_TOP"]
        for v, cam_token in enumerate(s["token"]):
            uv_dk, depth_dk, _ = nusc.explorer.map_pointcloud_to_image(lidar_token, cam_token, min_dist=LIDAR_DEPTH_MIN_M)
            T = T_cam_lidar(_f64(s["T_global_ego"][v]), _f64(s["T_ego_cam"][v]), _f64(s["T_global_ego_lidar"]),
                            _f64(s["T_ego_lidar"]))
            uv, z, _ = project_points(s["lidar_points"].numpy(), T, _f64(s["K"][v]), LIDAR_DEPTH_MIN_M)
            inside = (uv[:, 0] > 1) & (uv[:, 0] < W - 1) & (uv[:, 1] > 1) & (uv[:, 1] < H - 1)  # the devkit's margin
            assert inside.sum() == uv_dk.shape[1] > 0
            np.testing.assert_allclose(z[inside], depth_dk, atol=1e-4)
            np.testing.assert_allclose(uv[inside], uv_dk[:2].T, atol=1e-4)
            clear = np.all(np.abs(uv_dk[:2].T % 1 - 0.5) > 1e-4, axis=1)  # not on a pixel boundary
            np.testing.assert_array_equal(np.round(uv[inside][clear]), np.round(uv_dk[:2].T[clear]))  # same pixels
            # the depth target: nearest devkit point per pixel (pixel = round(u), OpenCV centres), 1-64 m
            ref = np.zeros((H, W))
            for (u, vv), d in zip(uv_dk[:2].T, depth_dk):
                i, j = int(np.round(u)), int(np.round(vv))
                if d <= LIDAR_DEPTH_MAX_M and (ref[j, i] == 0 or d < ref[j, i]):
                    ref[j, i] = d
            got = s["lidar_depth"][v].numpy()
            np.testing.assert_allclose(got[2:H - 2, 2:W - 2], ref[2:H - 2, 2:W - 2], atol=1e-4)
            checked += int((ref[2:H - 2, 2:W - 2] > 0).sum())
    assert checked > 100


def test_depth_targets_follow_the_resize_and_vanish_on_sweep_anchors(shards):
    ds = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), with_lidar=True, lidar_depth_size=(32, 18))
    s = next(iter(ds))
    assert s["lidar_depth"].shape == (6, 18, 32)
    for v in range(6):
        T = T_cam_lidar(_f64(s["T_global_ego"][v]), _f64(s["T_ego_cam"][v]), _f64(s["T_global_ego_lidar"]),
                        _f64(s["T_ego_lidar"]))
        uv, z, _ = project_points(s["lidar_points"].numpy(), T, _f64(s["K"][v]), LIDAR_DEPTH_MIN_M)  # at 64x36
        # a half-size pixel centre i sits at full-size coordinate 2i + 0.5 (pixel-area resize, OpenCV centres)
        i, j = np.round((uv[:, 0] + 0.5) / 2 - 0.5).astype(int), np.round((uv[:, 1] + 0.5) / 2 - 0.5).astype(int)
        ref = np.zeros((18, 32))
        for a, b, d in zip(i, j, z):
            if 0 <= a < 32 and 0 <= b < 18 and d <= LIDAR_DEPTH_MAX_M and (ref[b, a] == 0 or d < ref[b, a]):
                ref[b, a] = d
        np.testing.assert_allclose(s["lidar_depth"][v].numpy(), ref, atol=1e-4)
    sweeps = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), anchor="sweeps", lidar_depth_size=(32, 18))
    kinds = {bool(s["lidar_depth"].any()) for s in sweeps}
    assert kinds == {True, False}  # key frames have points, sweeps none


def test_lidar_depth_loss_is_zero_at_the_target_and_l1_elsewhere():
    cfg = make_config("cpu-tiny", ["w_lidar_depth=1.0"])
    rng = torch.Generator().manual_seed(0)
    target = torch.where(torch.rand(2, 6, 9, 16, generator=rng) < 0.1, torch.rand(2, 6, 9, 16, generator=rng) * 40 + 2,
                         torch.zeros(()))
    pred = torch.where(target > 0, target, torch.full_like(target, 7.0)).unsqueeze(2).requires_grad_()
    out, batch = {"depth": pred, "alpha": torch.ones_like(pred)}, {"lidar_depth": target}
    assert lidar_depth_loss(cfg, batch, out).item() == pytest.approx(0.0, abs=1e-7)
    out2 = {"depth": pred + 1.5, "alpha": torch.ones_like(pred)}
    loss = lidar_depth_loss(cfg, batch, out2)
    assert loss.item() == pytest.approx(1.5, rel=1e-6)
    loss.backward()
    hit = (target > 0).unsqueeze(2)
    assert torch.all(pred.grad[~hit] == 0)
    assert torch.allclose(pred.grad[hit], torch.full_like(pred.grad[hit], 1.0 / int(hit.sum())))
    none = lidar_depth_loss(cfg, {"lidar_depth": torch.zeros_like(target)}, out2)
    assert none.item() == 0.0 and none.requires_grad


def test_pretrain_with_lidar_depth_trains_the_term(shards, tmp_path):
    from visionpad.train.pretrain import run_pretrain

    tiny = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
            "vel_hidden=8", "gs_hidden=16", "warmup_steps=0", "log_every=1", "preview_every=0", "ckpt_every=100",
            "lr=5e-3", "w_lidar_depth=1.0", "w_img=0", "w_vel=0", "w_pc=0", "use_velocity=False",
            "use_photometric=False", "max_steps=30", "bev_rot_deg=0"]
    run_pretrain(make_config("cpu-tiny", tiny), str(shards), str(tmp_path / "r"))
    import json

    recs = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    ld = [r["lidar_depth"] for r in recs if "lidar_depth" in r]
    assert len(ld) == 30 and np.mean(ld[-5:]) < 0.7 * np.mean(ld[:5])
