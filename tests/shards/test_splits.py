"""Training scenes default to the devkit's train split; evaluation warns when it scores training scenes."""

import json
import logging

from visionpad.config import make_config
from visionpad.shards.splits import default_splits, resolve_train_split
from visionpad.train import build
from visionpad.train.run_folder import trained_scenes_scored


def test_default_train_split_excludes_val_scenes_and_all_includes_them(shards):
    from nuscenes.utils.splits import mini_val

    assert default_splits(str(shards)) == ("mini_train", "mini_val")
    assert resolve_train_split("", str(shards)) == "mini_train" and resolve_train_split("all", str(shards)) is None
    plain = build.dataset(make_config("cpu-tiny"), str(shards), "train")
    every = build.dataset(make_config("cpu-tiny", ["train_split=all"]), str(shards), "train")
    assert not set(plain.scene_names) & set(mini_val)
    assert set(mini_val) <= set(every.scene_names) and len(every.scene_names) == len(plain.scene_names) + 2


def test_scoring_a_training_scene_warns(tmp_path, caplog):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "scenes.json").write_text(json.dumps({"scene_names": ["scene-0061", "scene-0103"]}))
    with caplog.at_level(logging.WARNING):
        leak = trained_scenes_scored(run / "checkpoints" / "last.pt", ["scene-0103", "scene-0916"])
    assert leak == ["scene-0103"] and "not held-out" in caplog.text
    assert trained_scenes_scored(run / "checkpoints" / "last.pt", ["scene-0916"]) == []
    assert trained_scenes_scored(tmp_path / "elsewhere" / "x.pt", ["scene-0103"]) == []  # no run record: silent
