"""Validation during training (``eval_every``): the logged values are the task's own evaluation of the model at
that step, best.pt follows them, early stopping counts them, a resume keeps them, training is unchanged by them."""

import json

import pytest

from visionpad.config import ConfigError, make_config
from visionpad.train.checkpoint import load_checkpoint
from visionpad.train.tasks.pretrain.evaluation import evaluate
from visionpad.train.finetune import run_finetune
from visionpad.train.pretrain import run_pretrain
from visionpad.train.recipe import run_training
from visionpad.train.tasks.pretrain.task import PretrainTask

from .test_finetune import cfg_maker

TINY = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
        "vel_hidden=8", "gs_hidden=16", "warmup_steps=2", "log_every=1", "preview_every=0", "ckpt_every=100",
        "schedule_steps=6", "lr=3e-3"]
VAL = ["eval_every=2", "eval_max_samples=4"]


def records(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def validated(run, key):
    return {r["step"]: r[key] for r in records(run) if key in r}


@pytest.fixture(scope="module")
def pretrained_with_validation(shards, tmp_path_factory):
    run = tmp_path_factory.mktemp("val") / "a"
    summary = run_pretrain(make_config("cpu-tiny", TINY + VAL + ["max_steps=6"]), str(shards), str(run))
    return run, summary


def test_logged_values_are_the_evaluation_of_the_checkpoint_at_that_step(pretrained_with_validation, shards):
    run, summary = pretrained_with_validation
    assert (run / "curves.png").stat().st_size > 1000  # the run's losses with its validation curve beside them
    vals = validated(run, "val_abs_rel")
    assert sorted(vals) == [2, 4, 6]
    for name in ("last.pt", "best.pt"):
        ck = run / "checkpoints" / name
        step = load_checkpoint(ck)["step"]
        again = evaluate(ck, str(shards), "mini_val", 4)["depth_lidar"]["metric"]["abs_rel"]
        assert again == pytest.approx(vals[step], rel=1e-9, abs=1e-12), name
    best_step = min(vals, key=vals.get)  # AbsRel: lower is better
    assert load_checkpoint(run / "checkpoints" / "best.pt")["step"] == best_step
    assert summary["best_val"] == pytest.approx(vals[best_step]) and not summary["stopped_early"]
    assert all("val_a1" in r and r["val_s"] > 0 for r in records(run) if "val_abs_rel" in r)


def test_validation_leaves_training_unchanged_and_a_resume_keeps_its_history(pretrained_with_validation, shards,
                                                                             tmp_path):
    run, _ = pretrained_with_validation
    plain, resumed = tmp_path / "plain", tmp_path / "resumed"
    run_pretrain(make_config("cpu-tiny", TINY + ["max_steps=6"]), str(shards), str(plain))
    assert [r["total"] for r in records(plain)] == [r["total"] for r in records(run)]
    run_pretrain(make_config("cpu-tiny", TINY + VAL + ["max_steps=4"]), str(shards), str(resumed))
    run_pretrain(make_config("cpu-tiny", TINY + VAL + ["max_steps=6"]), str(shards), str(resumed), resume=True)
    assert validated(resumed, "val_abs_rel") == validated(run, "val_abs_rel")
    a, b = (load_checkpoint(r / "checkpoints" / "best.pt") for r in (run, resumed))
    assert a["step"] == b["step"] and a["best_val"] == b["best_val"]


CURVE = [0.5, 0.4, 0.45, 0.46, 0.3]  # a scripted validation curve (lower is better), to test the bookkeeping


@pytest.fixture
def scripted(monkeypatch):
    def score(cls, checkpoint, shards, split, max_samples, out_dir):
        return {"val_abs_rel": CURVE[load_checkpoint(checkpoint)["step"] // 2 - 1]}

    monkeypatch.setattr(PretrainTask, "validation_scores", classmethod(score))


def test_early_stopping_counts_validations_without_improvement(shards, tmp_path, scripted):
    cfg = make_config("cpu-tiny", TINY + ["eval_every=2", "early_stop_patience=2", "max_steps=10",
                                          "schedule_steps=10"])
    s = run_training(cfg, PretrainTask(str(shards)), tmp_path / "run")
    assert s["stopped_early"] and s["steps"] == 8  # best at step 4, then 0.45 and 0.46 at steps 6 and 8
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "best.pt")["step"] == 4
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["step"] == 8
    assert s["best_val"] == 0.4


@pytest.mark.parametrize("task, head, key, read", [
    ("detection", (), "val_nds_clipped", lambda r: r["clipped"]["nds"]),
    ("map", ("map_hidden=8",), "val_miou_grid", lambda r: r["model_grid"]["bevfusion"]["miou"])])
def test_finetune_validation_is_the_tasks_evaluation(task, head, key, read, det_shards, tmp_path):
    from visionpad.train.tasks.detection.task import evaluate_detection
    from visionpad.train.tasks.map.task import evaluate_map

    run = tmp_path / task
    run_finetune(cfg_maker(task, *head)(steps=2, extra=["eval_every=2"]), str(det_shards), str(run))
    logged = validated(run, key)
    assert list(logged) == [2]
    ev = {"detection": evaluate_detection, "map": evaluate_map}[task]
    again = read(ev(run / "checkpoints" / "last.pt", str(det_shards), "val", tmp_path / "again", pictures=0))
    assert again == pytest.approx(logged[2], rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("override, key", [("eval_every=-1", "eval_every"), ("eval_max_samples=0", "eval_max_samples"),
                                           ("early_stop_patience=2", "early_stop_patience")])
def test_validation_keys_are_checked(override, key):
    with pytest.raises(ConfigError, match=key):
        make_config("cpu-tiny", [override])


def test_a_resumed_run_goes_on_with_its_best_value_and_patience(shards, tmp_path, scripted):
    def cfg(steps):
        return make_config("cpu-tiny", TINY + ["eval_every=2", "early_stop_patience=2", f"max_steps={steps}",
                                               "schedule_steps=10"])
    run = tmp_path / "run"
    first = run_training(cfg(6), PretrainTask(str(shards)), run)  # 0.5, 0.4 (best), 0.45
    assert not first["stopped_early"] and load_checkpoint(run / "checkpoints" / "last.pt")["evals_since_best"] == 1
    s = run_training(cfg(10), PretrainTask(str(shards)), run, resume=True)  # 0.46 at step 8: the 2nd miss
    assert s["stopped_early"] and s["steps"] == 8 and s["best_val"] == 0.4
    assert load_checkpoint(run / "checkpoints" / "best.pt")["step"] == 4


def test_every_task_has_a_validator():
    from visionpad.train.tasks import get_task, task_names

    assert all(get_task(n).validator is not None for n in task_names())
