"""Held-out train scenes (``holdout_scenes``, ``eval_split=holdout``): checkpoint selection on train scenes that no
fine-tune of any fraction trains on, scored by the devkit as the part of its split they are."""

from __future__ import annotations

import json

import pytest

from visionpad.config import ConfigError, make_config
from visionpad.datasets.subsets import holdout_scenes, select_scenes
from visionpad.shards.splits import registered_split, resolve_split
from visionpad.train import build
from visionpad.train.tasks.detection.task import evaluate_detection
from visionpad.train.finetune import run_finetune

from .test_finetune import det_cfg


def test_held_out_scenes_are_fixed_and_never_drawn_by_any_subset():
    tokens = [f"scene-token-{i:03d}" for i in range(40)]
    held = holdout_scenes(tokens, 4)
    assert len(held) == 4 and held == holdout_scenes(list(reversed(tokens)), 4) and holdout_scenes(tokens, 0) == []
    rest = [t for t in tokens if t not in held]
    for seed in (0, 1, 2):
        prev = set()
        for f in (0.1, 0.25, 0.5, 1.0):
            s = set(select_scenes(rest, f, seed))
            assert not s & set(held) and prev <= s
            prev = s


def test_training_leaves_the_holdout_out_and_validation_scores_only_it(det_shards, tmp_path):
    cfg = det_cfg(["holdout_scenes=1", "eval_split=holdout", "eval_every=2"], steps=2)
    names = build.holdout_names(cfg, str(det_shards))
    assert len(names) == 1
    ds = build.dataset(cfg, str(det_shards), "train")
    assert names[0] not in ds.scene_names and len(ds.scene_names) == 3  # 4 train scenes, one held out
    run = tmp_path / "ft"
    run_finetune(cfg, str(det_shards), str(run))
    trained = json.loads((run / "scenes.json").read_text())["scene_names"]
    assert names[0] not in trained
    rec = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    logged = [r for r in rec if "val_nds_clipped" in r]
    assert [r["step"] for r in logged] == [2]
    with build.holdout_split(cfg, str(det_shards)):
        assert resolve_split("holdout") == set(names)
        again = evaluate_detection(run / "validation" / "model.pt", str(det_shards), "holdout", tmp_path / "e",
                                   pictures=0)
        held = build.dataset(cfg, str(det_shards), "evaluate", split="holdout")
    assert again["clipped"]["nds"] == pytest.approx(logged[0]["val_nds_clipped"])
    assert held.scene_names == names and again["samples"] == held.num_samples > 0
    with pytest.raises(Exception, match="holdout"):
        resolve_split("holdout")  # only inside the context


def test_a_registered_split_is_scored_by_the_devkit_as_its_parent(det_shards, tmp_path):
    """The val scenes registered under another name score exactly as split val (the devkit's own numbers); a part
    of the train split scores only its own samples."""
    run = tmp_path / "ft"
    run_finetune(det_cfg(steps=2), str(det_shards), str(run))
    ck = run / "checkpoints" / "last.pt"
    ref = evaluate_detection(ck, str(det_shards), "val", tmp_path / "a", pictures=0)
    with registered_split("myval", resolve_split("val"), "val"):
        mine = evaluate_detection(ck, str(det_shards), "myval", tmp_path / "b", pictures=0)
    for view in ("clipped", "official"):
        assert mine[view]["nds"] == ref[view]["nds"] and mine[view]["map"] == ref[view]["map"]
        assert mine[view]["gt_boxes_per_class"] == ref[view]["gt_boxes_per_class"]
    train = sorted(resolve_split("train") & set(json.loads((run / "scenes.json").read_text())["scene_names"]))
    with registered_split("part", train[:2], "train"):
        part = evaluate_detection(ck, str(det_shards), "part", tmp_path / "c", pictures=0)
    with registered_split("whole", train, "train"):
        whole = evaluate_detection(ck, str(det_shards), "whole", tmp_path / "d", pictures=0)
    assert 0 < part["samples"] < whole["samples"]
    assert sum(part["official"]["gt_boxes_per_class"].values()) < sum(whole["official"]["gt_boxes_per_class"].values())


def test_holdout_keys_are_checked():
    with pytest.raises(ConfigError, match="eval_split"):
        det_cfg(["eval_split=holdout"])
    with pytest.raises(ConfigError, match="holdout_scenes"):
        make_config("cpu-tiny", ["holdout_scenes=-1"])
