"""Historical input frames of the dataset against the devkit's prev chains."""

import numpy as np
import pytest

from tests.devkit_helpers import T_devkit as T
from visionpad.datasets import AdjacentFrameDataset
from visionpad.datasets.adjacent import DEFAULT_MAX_GAP_US


def test_history_follows_each_cameras_prev_chain_and_stands_in_at_a_scene_start(shards, nusc):
    plain = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), anchor="sweeps")
    ds = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), anchor="sweeps", history=(2, 4))
    assert len(ds) == len(plain)  # history never drops a sample
    assert "history" not in next(iter(plain)) and "history" not in plain.identity()
    stand_ins = 0
    for s in ds:
        assert sorted(s["history"]) == [-4, -2]
        for h in (2, 4):
            f = s["history"][-h]
            for v, tok in enumerate(s["token"]):
                walk, steps = nusc.get("sample_data", tok), 0
                while steps < h and walk["prev"]:
                    prev = nusc.get("sample_data", walk["prev"])
                    if walk["timestamp"] - prev["timestamp"] > DEFAULT_MAX_GAP_US:  # dropped frames: a gap
                        break
                    walk, steps = prev, steps + 1
                assert f["token"][v] == walk["token"]          # the frame h sweeps back, else the oldest there is
                assert bool(f["valid"][v]) == (steps == h)
                stand_ins += steps < h
                cur = nusc.get("sample_data", tok)
                assert f["dt_s"][v].item() == pytest.approx((walk["timestamp"] - cur["timestamp"]) / 1e6, abs=1e-6)
                Te = np.linalg.inv(T(nusc.get("ego_pose", walk["ego_pose_token"]))) @ \
                    T(nusc.get("ego_pose", cur["ego_pose_token"]))
                np.testing.assert_allclose(f["T_egoadj_ego"][v].numpy(), Te, atol=2e-5)
    assert stand_ins > 0
