"""The per-task fields a sample composes (``visionpad.datasets.fields``)."""

import numpy as np

from tests.geometry.test_lidar import _f64
from visionpad.datasets import AdjacentFrameDataset, LidarDepth, LidarPoints
from visionpad.geometry.lidar import LIDAR_DEPTH_MAX_M, LIDAR_DEPTH_MIN_M, T_cam_lidar, project_points


def test_depth_targets_follow_the_resize_and_vanish_on_sweep_anchors(shards):
    ds = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), fields=(LidarPoints(), LidarDepth((32, 18))))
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
    sweeps = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), anchor="sweeps", fields=(LidarDepth((32, 18)),))
    kinds = {bool(s["lidar_depth"].any()) for s in sweeps}
    assert kinds == {True, False}  # key frames have points, sweeps none


def test_the_earlier_keyword_spelling_gives_the_same_samples_with_one_notice(shards, caplog):
    import logging

    import torch

    from visionpad.datasets import Boxes

    new = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), fields=(LidarPoints(), Boxes(),
                                                                               LidarDepth((16, 9))))
    with caplog.at_level(logging.WARNING, "visionpad.datasets.adjacent"):
        old = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), with_lidar=True, with_boxes=True,
                                   lidar_depth_size=(16, 9))
        AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), with_lidar=True)
    notices = [r.getMessage() for r in caplog.records if "deprecated" in r.getMessage()]
    assert len(notices) == 3 and any("fields=(LidarDepth(size),)" in n for n in notices), notices  # once per name
    a, b = next(iter(new)), next(iter(old))
    assert set(a) == set(b) and {"lidar_points", "boxes", "lidar_depth"} <= set(a)
    assert torch.equal(a["lidar_depth"], b["lidar_depth"]) and torch.equal(a["lidar_points"], b["lidar_points"])
    import pytest

    with pytest.raises(TypeError, match="with_lidr"):
        AdjacentFrameDataset(str(shards), with_lidr=True)
