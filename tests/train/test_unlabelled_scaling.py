"""The unlabelled-data axis of the data-efficiency experiment: pre-training worlds disjoint from the labelled world
(built and checked on their tables), the budget rule, and the command end to end (report, figure, kept runs)."""

import json
from dataclasses import replace
from pathlib import Path

import pytest
from nuscenes.utils.splits import train, val

from visionpad.synth import generate
from visionpad.synth.writer import SynthOptions
from visionpad.train.data_efficiency import ExperimentOptions, run_experiment
from visionpad.train.data_efficiency.options import arm_label, arm_order, parse_unlabelled, unlabelled_init
from visionpad.train.data_efficiency.runner import check_options
from visionpad.train.data_efficiency.unlabelled import (budget_steps, check_disjoint, labelled_train_scenes,
                                                         pretraining_runs, world_options)

TINY = dict(scenes=5, seconds=1.0, width=32, height=18, workers=1)


def _tables(root: Path, table: str) -> list[dict]:
    return json.loads((root / "v1.0-trainval" / f"{table}.json").read_text())


def _labelled_world(opt: ExperimentOptions, root: Path) -> Path:
    """The labelled world as the experiment writes it (world.prepare_world's synth options)."""
    generate(SynthOptions(out=str(root), version="v1.0-trainval", scenes=opt.scenes, seconds=opt.seconds,
                          width=opt.width, height=opt.height, seed=opt.world_seed, supersample=1, all_classes=True,
                          occ_voxel=1.0, occ3d=False))
    return root


def test_no_labelled_or_val_scene_enters_a_pretraining_world(tmp_path):
    opt = ExperimentOptions(out=str(tmp_path), **TINY)
    labelled = _labelled_world(opt, tmp_path / "labelled")
    lab_names = {s["name"] for s in _tables(labelled, "scene")}
    lab_tokens = {r["token"] for t in ("scene", "sample", "sample_data") for r in _tables(labelled, t)}
    assert lab_names & set(val) and lab_names & set(train)  # the labelled world has val and train scenes
    for n in (2, 3):
        root = generate(world_options(opt, tmp_path / f"u{n}", n))
        names = [s["name"] for s in _tables(root, "scene")]
        tokens = {r["token"] for t in ("scene", "sample", "sample_data") for r in _tables(root, t)}
        assert len(names) == n and set(names) <= set(train) and not set(names) & set(val)
        assert not set(names) & lab_names and not tokens & lab_tokens
        # the generator's later scenes: other content, not the labelled scenes under new names
        lab_first = {s["token"]: s for s in _tables(labelled, "sample")}
        assert all(s["timestamp"] > max(x["timestamp"] for x in lab_first.values()) for s in _tables(root, "sample"))
        rec = check_disjoint(labelled, root)
        assert rec["scenes"] == n and rec["names_shared"] == rec["tokens_shared"] == 0
        assert rec["tokens_checked"] == len(tokens)
    # a world that overlaps the labelled one (its scenes from index 3 on: the labelled world's 4th and 5th) is refused
    overlap = generate(replace(world_options(opt, tmp_path / "overlap", 2), scene_offset=3))
    with pytest.raises(ValueError, match="shares 1 scene name"):
        check_disjoint(labelled, overlap)


def test_scene_offset_needs_trainval_and_enough_train_names(tmp_path):
    with pytest.raises(ValueError, match="v1.0-trainval"):
        generate(SynthOptions(out=str(tmp_path / "m"), scenes=2, scene_offset=4))
    with pytest.raises(ValueError, match="train names"):
        generate(SynthOptions(out=str(tmp_path / "t"), version="v1.0-trainval", scenes=10, scene_offset=695))


def test_budget_rule_and_run_names():
    opt = ExperimentOptions(pretrain_scenes=(24, 96, 384), budget_scenes=96, budget_steps=(1000, 4267, 16000))
    assert labelled_train_scenes(opt) == 18  # 24 scenes: 6 val + 18 train
    assert [budget_steps(opt, n) for n in (24, 96, 384)] == [1067, 4267, 17067]  # 800 / 18 steps a scene
    # the 96-scene world under the rule is on both axes and trained once
    assert pretraining_runs(opt) == [(24, 1067), (96, 4267), (384, 17067), (96, 1000), (96, 16000)]
    assert budget_steps(replace(opt, pretrain_steps_per_scene=10.0), 96) == 960
    name = unlabelled_init(96, 4267)
    assert parse_unlabelled(name) == (96, 4267) and parse_unlabelled("scratch") is None
    assert arm_label(name) == "gs on 96 unlabelled scenes (4267 steps)"
    assert sorted(["u96-1000", "scratch", "u24-1067", "pretrained"], key=arm_order) == \
        ["pretrained", "scratch", "u24-1067", "u96-1000"]


@pytest.mark.parametrize("kw,match", [
    (dict(pretrain_scenes=(24,), arms=("gs",)), "must include scratch"),
    (dict(budget_scenes=96), "both budget_scenes and budget_steps"),
    (dict(budget_steps=(10,)), "both budget_scenes and budget_steps"),
    (dict(pretrain_scenes=(0,)), "positive whole numbers"),
    (dict(pretrain_scenes=(690,)), "more than the devkit's 700 train scene names"),
])
def test_unlabelled_options_are_checked(kw, match):
    with pytest.raises(ValueError, match=match):
        check_options(ExperimentOptions(**kw))


@pytest.mark.slow
def test_tiny_unlabelled_axis_end_to_end(tmp_path):
    # 5 scenes = 1 val + 4 train; 2 pre-training steps over 4 train scenes = 0.5 steps a scene
    opt = ExperimentOptions(out=str(tmp_path / "de"), scenes=5, seconds=1.5, width=64, height=36, pretrain_steps=2,
                            fractions=(1.0,), seeds=(0,), epochs=1, arms=("scratch",), pretrain_scenes=(2, 4),
                            budget_scenes=2, budget_steps=(3,))
    stages: list = []
    res = run_experiment(opt, stage=stages.append)
    out = tmp_path / "de"
    assert [(r["scenes"], r["steps"]) for r in res["unlabelled"]] == [(2, 1), (4, 2), (2, 3)]
    assert {r["init"] for r in res["runs"]} == {"scratch", "u2-1", "u4-2", "u2-3"}
    for r in res["unlabelled"]:
        assert r["world"]["disjoint"]["tokens_shared"] == 0 and r["world"]["images"] > 0
        assert r["pretrain_s"] > 0 and 0 < r["depth_abs_rel"] < 10 and "total" in r["losses"]
        ck = out / "pretrain_unlabelled" / f"{r['scenes']}-{r['steps']}" / "checkpoints" / "last.pt"
        assert ck.exists()
    # each fine-tune started from its own encoder, and trained on the labelled world's train scenes only
    u4 = json.loads((out / "finetune" / "det_1_u4-2_s0" / "config.json").read_text())
    assert u4["init"].endswith("pretrain_unlabelled/4-2/checkpoints/last.pt")
    pre_names = {s["name"] for s in _tables(out / "data" / "unlabelled_4" / "synth", "scene")}
    assert not pre_names & {n for r in res["runs"] for n in r["scenes"]}
    report = (out / "report.md").read_text()
    assert "## Pre-training on unlabelled scenes" in report and "| 4 scenes | 2 |" in report
    assert "2 scenes, 1 steps" in report and "3 steps" in report
    assert (out / "nds_vs_pretrain_scenes.png").stat().st_size > 1000
    # kept runs are reused: nothing is written or trained again
    stages.clear()
    again = run_experiment(opt, stage=stages.append)
    assert json.dumps(again["runs"]) == json.dumps(res["runs"])
    assert not [s for s in stages if s.startswith(("synth", "prep", "finetune")) or "steps on the" in s]
    # adding a size runs only what is new
    stages.clear()
    more = run_experiment(replace(opt, pretrain_scenes=(2, 4, 6)), stage=stages.append)
    assert {r["init"] for r in more["runs"]} == {"scratch", "u2-1", "u4-2", "u2-3", "u6-3"}
    assert [s for s in stages if s.startswith("finetune")] == ["finetune det_1_u6-3_s0"]
    assert [s for s in stages if "steps on the" in s] == ["pretrain (6 unlabelled scenes): 3 steps on the train scenes"]
