"""Ground truth -> targets -> decoding -> submission -> the devkit's DetectionEval, on a synthetic
v1.0-trainval world read through the devkit; frames and the submission contract."""

import json

import numpy as np
import pytest
import torch

from visionpad.datasets import AdjacentFrameDataset, StreamingLoader
from visionpad.detection.decode import decode
from visionpad.detection.submission import SubmissionError, boxes_to_global, check_submission, make_submission
from visionpad.detection.targets import box_targets
from visionpad.io_utils import atomic_write_json
from visionpad.train.tasks.detection.evaluation import score_submission, split_sample_tokens
from visionpad.datasets import Boxes

# a fine grid (0.25 m cells) so that no two boxes share a cell: the round trip is then exact
FINE = ((-24.0, -24.0, -1.0), (24.0, 24.0, 7.0), (192, 192, 4))
REACH_M = 23.0  # the devkit measures range from the LIDAR_TOP ego pose, the grid is centred 0.2 m away


def _val(det_shards):
    return AdjacentFrameDataset(str(det_shards), shuffle=False, offsets=(), split="val", fields=(Boxes(),))


def test_boxes_come_in_the_cam_front_ego_frame(det_shards, det_nusc):
    from pyquaternion import Quaternion

    batch = next(iter(StreamingLoader(_val(det_shards))))
    tok = batch["sample_token"][0]
    sample = det_nusc.get("sample", tok)
    cam = det_nusc.get("sample_data", sample["data"]["CAM_FRONT"])
    lid = det_nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    ref_pose, lid_pose = det_nusc.get("ego_pose", cam["ego_pose_token"]), det_nusc.get("ego_pose", lid["ego_pose_token"])
    assert np.linalg.norm(np.subtract(ref_pose["translation"], lid_pose["translation"])) > 0.1  # a real offset
    bx = batch["boxes"][0]
    ann = {det_nusc.get("sample_annotation", a)["instance_token"]: det_nusc.get("sample_annotation", a) for a in sample["anns"]}
    q = Quaternion(ref_pose["rotation"])
    for i, inst in enumerate(bx["instance"]):
        a = ann[inst]
        c_ref = q.inverse.rotate(np.subtract(a["translation"], ref_pose["translation"]))
        np.testing.assert_allclose(bx["center"][i], c_ref, atol=1e-3)


def test_reference_to_global_round_trip_is_exact(det_shards, det_nusc):
    from pyquaternion import Quaternion

    for batch in StreamingLoader(_val(det_shards)):
        bx = batch["boxes"][0]
        n = len(bx["category"])
        det = {"score": np.ones(n), "label": np.zeros(n, int), "center": bx["center"], "size_wlh": bx["size_wlh"],
               "yaw": bx["yaw"], "velocity": np.nan_to_num(bx["velocity"][:, :2])}
        recs = boxes_to_global(det, batch["T_global_ego"][0, 0].numpy(), batch["sample_token"][0])
        sample = det_nusc.get("sample", batch["sample_token"][0])
        ann = {det_nusc.get("sample_annotation", a)["instance_token"]: det_nusc.get("sample_annotation", a)
               for a in sample["anns"]}
        for r, inst in zip(recs, bx["instance"]):
            a = ann[inst]
            np.testing.assert_allclose(r["translation"], a["translation"], atol=2e-3)
            assert Quaternion.absolute_distance(Quaternion(r["rotation"]), Quaternion(a["rotation"])) < 1e-4
            v = det_nusc.box_velocity(a["token"])[:2]
            if np.isfinite(v).all():
                np.testing.assert_allclose(r["velocity"], v, atol=1e-3)


def test_ground_truth_through_the_whole_chain_scores_ap_1(det_shards, det_nusc, tmp_path):
    results = {}
    for batch in StreamingLoader(_val(det_shards)):
        heat, reg, _, kept = box_targets(batch["boxes"][0], *FINE)
        logits = torch.logit(torch.from_numpy(heat).clamp(1e-4, 1 - 1e-4))[None]
        det = decode(logits, torch.from_numpy(reg)[None], *FINE, top_k=len(kept))[0]
        assert len(det["score"]) == len(kept)
        tok = batch["sample_token"][0]
        results[tok] = boxes_to_global(det, batch["T_global_ego"][0, 0].numpy().astype(np.float64), tok)
    path = tmp_path / "results_nusc.json"
    atomic_write_json(path, make_submission(results))
    m = score_submission(det_nusc, path, "val", tmp_path / "eval", clip_range_m=REACH_M)
    present = m["classes_present"]
    assert len(present) >= 6, str(m["gt_boxes_per_class"])
    for c in present:
        assert m["ap_per_class"][c] == pytest.approx(1.0), (c, m["ap_per_class"])
    for c in present:  # the devkit's mean TP errors count an absent class as 1
        e = m["tp_errors_per_class"][c]
        assert e["trans_err"] < 5e-3 and e["scale_err"] < 1e-3, (c, e)
        assert c == "traffic_cone" or e["orient_err"] < 1e-3, (c, e)  # (cones have no orientation error)
    assert m["map"] == pytest.approx(len(present) / 10)  # absent classes count as AP 0 (the devkit's rule)


def test_empty_submission_scores_zero_and_a_missing_token_is_refused(det_shards, det_nusc, tmp_path):
    toks = split_sample_tokens(det_nusc, "val")
    path = tmp_path / "empty.json"
    atomic_write_json(path, make_submission({t: [] for t in toks}))
    m = score_submission(det_nusc, path, "val", tmp_path / "e")
    assert m["nds"] == 0.0 and m["map"] == 0.0
    atomic_write_json(path, make_submission({t: [] for t in toks[1:]}))
    with pytest.raises(SubmissionError, match=r"1 missing \(first \['" + toks[0]):
        score_submission(det_nusc, path, "val", tmp_path / "e")
    path.write_text("{not json")
    with pytest.raises(SubmissionError, match="not a readable submission JSON"):
        score_submission(det_nusc, path, "val", tmp_path / "e")
    bad = make_submission({t: [] for t in toks})
    bad["results"][toks[0]] = [{"detection_name": "tank", "translation": [0, 0, 0], "size": [1, 1, 1],
                                "rotation": [1, 0, 0, 0], "velocity": [0, 0], "detection_score": 0.5}]
    with pytest.raises(SubmissionError, match="'tank' is not one of"):
        check_submission(bad, toks)
    json.dumps(bad)  # the refused submission was a valid JSON object: the check is ours, not a parse error
