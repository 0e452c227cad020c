"""Targets, losses and decoding against brute-force references and exact round trips."""

import math

import numpy as np
import pytest
import torch

from visionpad.detection.classes import CLASS_INDEX, attribute_for
from visionpad.detection.decode import decode
from visionpad.detection.targets import REG_FIELDS, box_targets, draw_gaussian, gaussian_radius
from visionpad.detection.loss import gaussian_focal_loss, regression_l1

GRID = ((-8.0, -8.0, -1.0), (8.0, 8.0, 3.0), (32, 32, 2))  # 0.5 m cells


def _boxes(rng, n):
    cats = ["vehicle.car", "human.pedestrian.adult", "movable_object.trafficcone", "vehicle.truck", "vehicle.bicycle"]
    return {"center": np.c_[rng.uniform(-7.5, 7.5, (n, 2)), rng.uniform(0.2, 2.0, n)].astype(np.float32),
            "size_wlh": rng.uniform(0.4, 3.0, (n, 3)).astype(np.float32),
            "yaw": rng.uniform(-np.pi, np.pi, n).astype(np.float32),
            "velocity": np.c_[rng.uniform(-5, 5, (n, 2)), np.zeros(n)].astype(np.float32),
            "category": [cats[i % len(cats)] for i in range(n)], "num_lidar_pts": np.full(n, 3)}


def test_draw_gaussian_matches_a_loop_and_clips_at_the_border():
    heat = np.zeros((10, 7), np.float32)
    heat[0, 0] = 0.9
    draw_gaussian(heat, 1, 5, 2)
    ref = np.zeros((10, 7))
    ref[0, 0] = 0.9
    sigma = 5 / 6
    for i in range(10):
        for j in range(7):
            if abs(i - 1) <= 2 and abs(j - 5) <= 2:
                ref[i, j] = max(ref[i, j], math.exp(-((i - 1) ** 2 + (j - 5) ** 2) / (2 * sigma ** 2)))
    np.testing.assert_allclose(heat, ref, rtol=1e-6)


def test_gaussian_radius_grows_with_the_box_and_shrinks_with_the_overlap():
    assert gaussian_radius(4, 2, 0.1) < gaussian_radius(8, 4, 0.1)
    assert gaussian_radius(8, 4, 0.7) < gaussian_radius(8, 4, 0.1)
    # a square box of side a at overlap o: the first case solves r^2 - 2a r + a^2 (1-o)/(1+o) = 0
    a, o = 10.0, 0.5
    r1 = (2 * a + math.sqrt(4 * a * a - 4 * a * a * (1 - o) / (1 + o))) / 2
    assert gaussian_radius(a, a, o) <= r1


def test_targets_decode_round_trip_is_exact():
    rng = np.random.default_rng(0)
    b = _boxes(rng, 12)
    heat, reg, wt, kept = box_targets(b, *GRID)
    assert len(kept) == 12 and len(set(map(tuple, kept[:, 1:]))) == 12  # one cell each at 0.5 m
    logits = torch.logit(torch.from_numpy(heat).clamp(1e-4, 1 - 1e-4))[None]
    det = decode(logits, torch.from_numpy(reg)[None], *GRID, top_k=12)[0]
    assert torch.all(det["score"] > 0.999)
    order = [int(np.argmin(np.linalg.norm(b["center"][:, :2] - c[:2].numpy(), axis=1))) for c in det["center"]]
    assert sorted(order) == list(range(12))
    for k, m in enumerate(order):
        assert int(det["label"][k]) == CLASS_INDEX[{"vehicle.car": "car", "human.pedestrian.adult": "pedestrian",
                                                     "movable_object.trafficcone": "traffic_cone",
                                                     "vehicle.truck": "truck", "vehicle.bicycle": "bicycle"}[b["category"][m]]]
        np.testing.assert_allclose(det["center"][k].numpy(), b["center"][m], atol=1e-5)
        np.testing.assert_allclose(det["size_wlh"][k].numpy(), b["size_wlh"][m], rtol=1e-5)
        assert abs(math.remainder(float(det["yaw"][k]) - float(b["yaw"][m]), 2 * math.pi)) < 1e-5
        np.testing.assert_allclose(det["velocity"][k].numpy(), b["velocity"][m][:2], atol=1e-5)


def test_targets_drop_boxes_outside_the_grid_unknown_classes_and_unseen_boxes():
    b = _boxes(np.random.default_rng(1), 5)
    b["center"][0, 0] = 8.01        # beyond x max
    b["center"][1, 2] = 3.5         # above the grid
    b["category"][2] = "static_object.bicycle_rack"
    b["num_lidar_pts"][3] = 0       # never scored by the devkit
    b["velocity"][4, 0] = np.nan    # a single annotation: velocity unknown, weight 0
    heat, reg, wt, kept = box_targets(b, *GRID)
    assert len(kept) == 1 and heat.max() == 1.0 and heat[:, kept[0, 1], kept[0, 2]].max() == 1.0
    i, j = kept[0, 1:]
    assert wt[:8, i, j].tolist() == [1.0] * 8 and wt[8:, i, j].tolist() == [0.0, 0.0]
    assert np.isfinite(reg).all() and wt.sum() == 8


def test_focal_loss_matches_the_elementwise_formula():
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 5, 4)
    t = torch.rand(2, 3, 5, 4) * 0.9
    t[0, 1, 2, 3] = t[1, 0, 0, 0] = 1.0
    ref = 0.0
    for x, y in zip(logits.flatten().tolist(), t.flatten().tolist()):
        p = min(max(1 / (1 + math.exp(-x)), 1e-4), 1 - 1e-4)
        ref += -math.log(p) * (1 - p) ** 2 if y == 1 else -math.log(1 - p) * p ** 2 * (1 - y) ** 4
    assert float(gaussian_focal_loss(logits, t)) == pytest.approx(ref / 2, rel=1e-5)


def test_regression_l1_counts_only_weighted_cells():
    pred, tgt = torch.zeros(1, 10, 3, 3), torch.ones(1, 10, 3, 3)
    w = torch.zeros(1, 10, 3, 3)
    w[0, :, 1, 1] = 1
    w[0, 8:, 1, 1] = 0
    assert float(regression_l1(pred, tgt, w)) == pytest.approx(8.0)  # 8 fields of weight 1, one positive
    assert len(REG_FIELDS) == 10


def test_attribute_rule():
    assert attribute_for("car", 0.1, 0.0) == "vehicle.parked" and attribute_for("car", 1.0, 0.0) == "vehicle.moving"
    assert attribute_for("bicycle", 0.0, 3.0) == "cycle.with_rider"
    assert attribute_for("pedestrian", 0.0, 0.0) == "pedestrian.standing"
    assert attribute_for("traffic_cone", 5.0, 0.0) == ""
