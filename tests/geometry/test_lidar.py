"""LiDAR projection (the C+L depth targets and the depth evaluation's ground truth) against the devkit's own
``map_pointcloud_to_image`` on the synthetic world, and the C+L loss."""

import numpy as np

from visionpad.datasets import AdjacentFrameDataset
from visionpad.geometry.lidar import LIDAR_DEPTH_MAX_M, LIDAR_DEPTH_MIN_M, T_cam_lidar, project_points
from visionpad.datasets import LidarDepth, LidarPoints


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
    ds = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), fields=(LidarPoints(), LidarDepth((W, H))))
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






