"""Metrics against brute-force references, and evaluate / render on real shards."""

import numpy as np
import pytest
import torch

from visionpad.config import make_config
from visionpad.train.checkpoint import save_checkpoint
from visionpad.geometry.lidar import lidar_depth_map
from visionpad.depth_metrics import DepthAccumulator, depth_errors, points_in_box
from visionpad.synth.gt import occupancy_velocity_path
from visionpad.datasets import Boxes, LidarPoints
from visionpad.train import build


def test_depth_errors_by_hand():
    gt = np.array([2.0, 4.0, 10.0])
    pred = np.array([2.2, 3.0, 10.0])
    e = depth_errors(pred, gt)
    assert e["abs_rel"] == pytest.approx((0.1 + 0.25 + 0) / 3)
    assert e["rmse"] == pytest.approx(np.sqrt((0.04 + 1 + 0) / 3))
    assert e["a1"] == pytest.approx(2 / 3)  # 4/3 = 1.333 > 1.25
    acc = DepthAccumulator(0.5, 80)
    acc.add(np.full((4, 4), 5.0), np.full((4, 4), 10.0))
    r = acc.result()
    assert r["metric"]["abs_rel"] == pytest.approx(0.5) and r["median_scaled"]["abs_rel"] == pytest.approx(0.0)


def test_lidar_depth_map_nearest_wins_and_matches_loop():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-5, 5, (300, 2)), rng.uniform(1, 20, 300)]
    K = np.array([[20.0, 0, 15.5], [0, 20.0, 9.5], [0, 0, 1]])
    d = lidar_depth_map(pts, np.eye(4), K, 32, 20)
    ref = np.zeros((20, 32))
    for x, y, z in pts:
        u, v = int(np.round(20 * x / z + 15.5)), int(np.round(20 * y / z + 9.5))
        if 0 <= u < 32 and 0 <= v < 20 and (ref[v, u] == 0 or z < ref[v, u]):
            ref[v, u] = z
    np.testing.assert_array_equal(d, ref.astype(np.float32))


def test_points_in_box():
    p = np.array([[1.9, 0.0, 0.0], [0.0, 0.9, 0.0], [2.1, 0.0, 0.0], [0.0, 0.0, 1.1]])
    np.testing.assert_array_equal(points_in_box(p, np.zeros(3), np.array([2.0, 4.0, 2.0]), 0.0), [True, True, False, False])
    np.testing.assert_array_equal(points_in_box(p[:2] @ np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]]).T, np.zeros(3),
                                                np.array([2.0, 4.0, 2.0]), np.pi / 2), [True, True])


TINY = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
        "vel_hidden=8", "gs_hidden=16"]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    cfg = make_config("cpu-tiny", TINY)
    torch.manual_seed(0)
    p = tmp_path_factory.mktemp("ck") / "m.pt"
    save_checkpoint(p, {"model": build.pretrain_model(cfg).state_dict(), "config": cfg.to_dict()})
    return p


def test_evaluate_and_render_on_shards(ckpt, shards, tmp_path):
    from visionpad.train.tasks.pretrain.evaluation import evaluate, format_table
    from visionpad.train.render_export import render_export

    res = evaluate(ckpt, str(shards), split="mini_val", max_samples=2)
    assert res["samples"] == 2 and res["depth_lidar"]["images"] > 0 and res["depth_exact"]["images"] > 0
    assert 0 < res["depth_lidar"]["metric"]["abs_rel"] < 10 and res["image"]["psnr"] > 0
    assert {"epe_dynamic", "epe_static", "epe_dynamic_zero_baseline"} <= set(res["velocity"])
    # the static/moving split partitions the exact-GT pixels (images with < 5 pixels of a kind are skipped)
    n_st, n_mv = res["depth_exact_static"]["pixels"], res["depth_exact_moving"]["pixels"]
    assert n_st > 0 and n_st + n_mv <= res["depth_exact"]["pixels"]
    assert "abs_rel" in format_table(res) and "depth_exact_static" in format_table(res)
    n = render_export(ckpt, str(shards), str(tmp_path / "r"), split="mini_val", max_samples=1)
    assert n == 6
    d = np.load(sorted((tmp_path / "r" / "CAM_FRONT").glob("*.npy"))[0])
    assert d.shape == (18, 32) and d.dtype == np.float32 and len(list((tmp_path / "r").glob("CAM_*/*.png"))) == 6
    index = (tmp_path / "r" / "index.csv").read_text().splitlines()
    assert index[0] == "token,channel,timestamp_us,scene_name,sample_token,png,npy" and len(index) == 7
    row = index[1].split(",")
    assert row[1] == "CAM_FRONT" and (tmp_path / "r" / row[5]).exists() and row[5] == f"CAM_FRONT/{row[0]}.png"


def test_box_voxel_velocities_match_the_generators_occupancy(synth_root, shards):
    """The velocity metric's ground truth (annotated boxes through the devkit, rotated into the
    reference ego frame) equals the synthetic world's own per-voxel velocity grid, written by an
    independent path (analytic boxes at the key-frame time, in the lidar ego frame)."""
    from visionpad.datasets import AdjacentFrameDataset, StreamingLoader
    from visionpad.geometry.poses import invert_rigid_np
    from visionpad.train.tasks.pretrain.evaluation import box_voxel_velocities

    ds = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(1,), missing="mask",
                              fields=(Boxes(), LidarPoints()), verify="size")
    checked = 0
    for batch in StreamingLoader(ds):
        z = np.load(occupancy_velocity_path(synth_root, batch['sample_token'][0]))
        lo, vs, dims = z["grid_min"], float(z["voxel_size"]), z["labels"].shape
        axes = [lo[i] + (np.arange(dims[i]) + 0.5) * vs for i in range(3)]
        c_occ = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        T_ref_global = invert_rigid_np(batch["T_global_ego"][0].numpy()[0])
        T_ref_occ = T_ref_global @ z["T_global_ego"]
        c_ref = c_occ @ T_ref_occ[:3, :3].T + T_ref_occ[:3, 3]
        v_world = np.concatenate([z["velocity"].reshape(-1, 2).astype(np.float64), np.zeros((len(c_occ), 1))], 1)
        v_ref = (v_world @ T_ref_global[:3, :3].T)[:, :2]
        for inside, gv in box_voxel_velocities(batch, c_ref, grow=0.8):  # shrunk: no voxel on a box face
            np.testing.assert_allclose(v_ref[inside], np.broadcast_to(gv, v_ref[inside].shape), atol=0.02)
            checked += int(np.linalg.norm(gv) > 0.5)
    assert checked > 0, "no moving box was compared"
