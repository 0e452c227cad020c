"""Class maps and versions without devkit splits: the devkit's DetectionEval on given samples scores exactly what
its own split path scores, and a world whose categories carry Lyft's names scores, through the Lyft class map,
exactly what the nuScenes-named world scores."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from visionpad.detection.class_map import LYFT_CLASS_MAP, ClassMapError, read_class_map
from visionpad.detection.classes import detection_name
from visionpad.io_utils import atomic_write_json
from visionpad.train.tasks.detection.evaluation import score_submission, split_sample_tokens

# nuScenes category -> the name Lyft's tables give it (categories without a Lyft name keep theirs)
LYFT_NAMES = {"vehicle.car": "car", "vehicle.truck": "truck", "vehicle.bus.rigid": "bus",
              "vehicle.construction": "other_vehicle", "human.pedestrian.adult": "pedestrian",
              "vehicle.motorcycle": "motorcycle", "vehicle.bicycle": "bicycle", "animal": "animal"}


def _noisy_submission(nusc, path):
    """Every val annotation of a detection class as a prediction, shifted, rescored and with some left out: a
    submission with AP < 1 and non-zero errors, so that equal scores mean equal computations."""
    rng = np.random.default_rng(0)
    results = {}
    for tok in split_sample_tokens(nusc, "val"):
        recs = []
        for a_tok in nusc.get("sample", tok)["anns"]:
            a = nusc.get("sample_annotation", a_tok)
            name = detection_name(a["category_name"])
            if name is None or rng.random() < 0.2:
                continue
            v = np.nan_to_num(nusc.box_velocity(a_tok)[:2])
            recs.append({"sample_token": tok, "translation": list(np.add(a["translation"], rng.normal(0, 0.4, 3))),
                         "size": list(np.multiply(a["size"], rng.uniform(0.8, 1.2, 3))), "rotation": a["rotation"],
                         "velocity": list(v + rng.normal(0, 0.3, 2)), "detection_name": name,
                         "detection_score": float(rng.random()), "attribute_name": ""})
        results[tok] = recs
    atomic_write_json(path, {"meta": {"use_camera": True, "use_lidar": False, "use_radar": False,
                                      "use_map": False, "use_external": False}, "results": results})
    return path


KEYS = ("nds", "map", "tp_errors", "ap_per_class", "gt_boxes_per_class", "predictions_scored")


def test_own_samples_path_equals_the_devkits_split_path(det_nusc, tmp_path):
    path = _noisy_submission(det_nusc, tmp_path / "sub.json")
    ref = score_submission(det_nusc, path, "val", tmp_path / "a")
    own = score_submission(det_nusc, path, "val", tmp_path / "b", class_map={})
    assert 0 < ref["map"] < 1 and ref["tp_errors"]["trans_err"] > 0
    for k in KEYS:
        assert own[k] == ref[k], k


def test_lyft_names_through_the_lyft_class_map(det_root, det_nusc, tmp_path):
    from nuscenes.nuscenes import NuScenes

    lyft = tmp_path / "lyft"
    shutil.copytree(det_root / "v1.0-trainval", lyft / "v1.0-trainval")
    (lyft / "maps").symlink_to(det_root / "maps")
    cats = json.loads((lyft / "v1.0-trainval" / "category.json").read_text())
    renamed = 0
    for c in cats:
        renamed += c["name"] in LYFT_NAMES
        c["name"] = LYFT_NAMES.get(c["name"], c["name"])
    (lyft / "v1.0-trainval" / "category.json").write_text(json.dumps(cats))
    assert renamed == len(LYFT_NAMES)
    nusc_lyft = NuScenes("v1.0-trainval", str(lyft), verbose=False)
    path = _noisy_submission(det_nusc, tmp_path / "sub.json")
    ref = score_submission(det_nusc, path, "val", tmp_path / "a")
    got = score_submission(nusc_lyft, path, "val", tmp_path / "b", class_map=LYFT_CLASS_MAP)
    for k in KEYS:
        assert got[k] == ref[k], k
    # a category mapped to null is left out of the ground truth (and the others stay as they were)
    plain = score_submission(nusc_lyft, path, "val", tmp_path / "c", class_map={**LYFT_CLASS_MAP, "car": None})
    assert ref["gt_boxes_per_class"]["car"] > 0 and plain["gt_boxes_per_class"]["car"] == 0
    assert {k: v for k, v in plain["gt_boxes_per_class"].items() if k != "car"} == \
        {k: v for k, v in ref["gt_boxes_per_class"].items() if k != "car"}


def test_lyft_example_file_is_the_documented_map():
    from pathlib import Path

    f = Path(__file__).resolve().parents[2] / "docs" / "examples" / "lyft_class_map.json"
    assert read_class_map(f) == LYFT_CLASS_MAP


@pytest.mark.parametrize("text, msg", [("[1, 2]", "expected a JSON object"), ('{"car": "auto"}', "not a detection class"),
                                       ("{", "not JSON")])
def test_bad_class_map_is_one_line(tmp_path, text, msg):
    (tmp_path / "m.json").write_text(text)
    with pytest.raises(ClassMapError, match=msg):
        read_class_map(tmp_path / "m.json")
