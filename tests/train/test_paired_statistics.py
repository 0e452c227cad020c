"""The experiment's paired verdicts (``train.data_efficiency.paired``): re-scoring on drawn frames equals scoring
the drawn frames written out; a gain carried by one val frame is not separable, the same gain on every frame is;
the intervals are a function of the results alone."""

import numpy as np
import pytest

from visionpad.map.metrics import BevfusionIoU, UniadIoU
from visionpad.occupancy.classes import FREE, NUM_CLASSES
from visionpad.occupancy.metrics import OccupancyMetric, weighted_scores
from visionpad.train.data_efficiency import verdicts
from visionpad.train.data_efficiency.paired import paired_difference

CAR = 4  # an Occ3D semantic class


def _frame(rng, hit: float) -> np.ndarray:
    """One frame's confusion matrix: 100 car voxels of which ``hit`` are predicted car, the rest free."""
    c = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    c[CAR, CAR] = round(100 * hit)
    c[CAR, FREE] = 100 - c[CAR, CAR]
    c[FREE, FREE] = 1000 + int(rng.integers(0, 5))
    return c


def _res(hits: dict) -> dict:
    """{(fraction, init): [[hit per frame] per seed]} -> results of occupancy runs carrying frame records."""
    rng, runs = np.random.default_rng(0), []
    for (f, init), seeds in hits.items():
        for s, per_frame in enumerate(seeds):
            recs = [_frame(rng, h) for h in per_frame]
            m = OccupancyMetric()
            m.per_frame = [r.tolist() for r in recs]
            m.hist = sum(recs)
            m.frames = len(recs)
            runs.append({"fraction": f, "init": init, "seed": s, "model_grid": m.result(), "occ3d": m.result()})
    return {"options": {"task": "occupancy"}, "runs": runs}


def test_weighted_scores_equal_the_drawn_frames_written_out():
    rng = np.random.default_rng(1)
    frames = [_frame(rng, h) for h in rng.random(7)]
    w = rng.multinomial(7, np.full(7, 1 / 7))
    m = OccupancyMetric()
    for c, n in zip(frames, w):
        for _ in range(n):
            m.hist += c
    assert weighted_scores([f.tolist() for f in frames], w)["miou"] == pytest.approx(m.result()["miou"])

    # the map metrics the same way: a frame added twice is a weight of 2
    K = 6
    prob, gt = rng.random((3, K, 8, 8)), rng.random((3, K, 8, 8)) > 0.6
    once, twice = BevfusionIoU(), BevfusionIoU()
    u_once, u_twice = UniadIoU(), UniadIoU()
    for i, n in enumerate((1, 2, 0)):
        once.add(prob[i], gt[i])
        u_once.add(prob[i, :3], prob[i, 3], gt[i, :3], gt[i, 3])
        for _ in range(n):
            twice.add(prob[i], gt[i])
            u_twice.add(prob[i, :3], prob[i, 3], gt[i, :3], gt[i, 3])
    assert once.weighted(once.result()["frame_records"], [1, 2, 0])["miou"] == pytest.approx(twice.result()["miou"])
    assert u_once.weighted(u_once.result()["frame_records"], [1, 2, 0])["iou"] == pytest.approx(u_twice.result()["iou"])
    assert once.result()["miou"] != pytest.approx(twice.result()["miou"])


def test_a_gain_on_one_frame_is_not_separable_and_a_gain_on_every_frame_is():
    base = [[0.3] * 20, [0.31] * 20, [0.29] * 20]
    everywhere = [[h + 0.1 for h in s] for s in base]
    one_frame = [[0.3 + (2.0 if i == 0 else 0.0) * 0.35 for i in range(20)] for _ in range(3)]
    res = _res({(0.1, "pretrained"): everywhere, (0.1, "scratch"): base,
                (0.25, "pretrained"): one_frame, (0.25, "scratch"): base})
    v = verdicts(res)
    assert "**helps**" in v[0] and "20 val frames and 3 seeds" in v[0]
    p = paired_difference(res, "model_grid", "mIoU", 0.25, "pretrained")
    # every seed gains on the one frame: by the seeds alone this would be separable ...
    assert min(p["per_seed"]) > 0 and p["by"] == "frames and seeds"
    # ... but the frame draws that leave that frame out score no gain
    assert p["low"] <= 0 < p["high"] and "**no separable difference**" in v[1]
    assert "too few to separate" in v[1]
    # the observed difference is the mean of the per-seed differences of the table's means
    runs = {(r["fraction"], r["init"], r["seed"]): r["model_grid"]["miou"] for r in res["runs"]}
    assert p["diff"] == pytest.approx(np.mean([runs[(0.25, "pretrained", s)] - runs[(0.25, "scratch", s)]
                                               for s in range(3)]))


def test_intervals_are_a_function_of_the_results():
    res = _res({(0.1, "pretrained"): [[0.35, 0.4, 0.2, 0.5]] * 2, (0.1, "scratch"): [[0.3, 0.35, 0.3, 0.4]] * 2})
    a = paired_difference(res, "model_grid", "mIoU", 0.1, "pretrained")
    b = paired_difference(_res({(0.1, "pretrained"): [[0.35, 0.4, 0.2, 0.5]] * 2,
                                (0.1, "scratch"): [[0.3, 0.35, 0.3, 0.4]] * 2}), "model_grid", "mIoU", 0.1, "pretrained")
    assert a == b and a["low"] < a["diff"] < a["high"]
