"""The devkit's mAP recomputed from per-frame records (``visionpad.detection.frame_ap``) equals the devkit's own
DetectionEval: on every val frame (weights 1) and on a subset of them (weights 0 / 1, against the devkit run on
only those sample tokens), for a noisy submission with misses, shifts and false positives."""

import contextlib
import io

import numpy as np
import pytest

from visionpad.datasets import AdjacentFrameDataset, Boxes, StreamingLoader
from visionpad.detection.classes import CLASS_INDEX, detection_name
from visionpad.detection.frame_ap import weighted_map
from visionpad.detection.submission import boxes_to_global, make_submission
from visionpad.io_utils import atomic_write_json
from visionpad.train.tasks.detection.evaluation import detection_eval_of, score_submission, split_sample_tokens


def _noisy_submission(det_shards, path):
    rng = np.random.default_rng(0)
    results = {}
    ds = AdjacentFrameDataset(str(det_shards), shuffle=False, offsets=(), split="val", fields=(Boxes(),))
    for batch in StreamingLoader(ds):
        bx = batch["boxes"][0]
        names = [detection_name(c) for c in bx["category"]]
        keep = (rng.random(len(names)) > 0.2) & np.array([n is not None for n in names], bool)  # misses
        labels = [CLASS_INDEX[n] for n, k in zip(names, keep) if k]
        centre = bx["center"][keep] + rng.normal(0, 0.8, (keep.sum(), 3))  # shifts across the 0.5-4 m thresholds
        fp = rng.uniform(-20, 20, (6, 3))                            # false positives
        det = {"score": np.round(rng.random(keep.sum() + 6), 2),     # rounded: ties, as the devkit orders them
               "label": np.concatenate([np.array(labels, np.int64), rng.integers(0, 10, 6)]),
               "center": np.concatenate([centre, fp]), "size_wlh": np.concatenate([bx["size_wlh"][keep], np.ones((6, 3))]),
               "yaw": np.concatenate([bx["yaw"][keep], np.zeros(6)]), "velocity": np.zeros((keep.sum() + 6, 2))}
        tok = batch["sample_token"][0]
        results[tok] = boxes_to_global(det, batch["T_global_ego"][0, 0].numpy().astype(np.float64), tok)
    atomic_write_json(path, make_submission(results))


@pytest.mark.parametrize("clip", [None, 20.0])
def test_weighted_map_equals_the_devkit(det_shards, det_nusc, tmp_path, clip):
    path = tmp_path / "results_nusc.json"
    _noisy_submission(det_shards, path)
    m = score_submission(det_nusc, path, "val", tmp_path / "eval", clip_range_m=clip)
    rec = m["frame_records"]
    assert 0 < m["map"] < 1, m["map"]  # neither trivial case
    assert weighted_map(rec, np.ones(len(rec["tokens"]))) == pytest.approx(m["map"], abs=1e-9)

    # a subset of the frames: weights 0 / 1 against the devkit run on those sample tokens only
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.data_classes import DetectionConfig

    dc = config_factory("detection_cvpr_2019")
    if clip is not None:
        d = dc.serialize()
        d["class_range"] = {k: min(v, clip) for k, v in d["class_range"].items()}
        dc = DetectionConfig.deserialize(d)
    toks = split_sample_tokens(det_nusc, "val")
    subset = toks[::2]
    with contextlib.redirect_stdout(io.StringIO()):
        ev = detection_eval_of(det_nusc, dc, str(path), subset, str(tmp_path / "sub"))
        ref = ev.main(plot_examples=0, render_curves=False)["mean_ap"]
    w = np.array([1.0 if t in set(subset) else 0.0 for t in rec["tokens"]])
    assert weighted_map(rec, w) == pytest.approx(ref, abs=1e-9)
    assert ref != pytest.approx(m["map"], abs=1e-6)  # the subset really scores differently
