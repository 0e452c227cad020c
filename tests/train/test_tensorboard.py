"""TensorBoard event files of a run, read back with tensorboard's own reader: every scalar of metrics.jsonl, the
previews, the config as hparams, evaluation metrics; a resumed run purges what followed its checkpoint."""

import json

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from tests.train.test_pretrain import cfg_for
from visionpad.train import tensorboard_log
from visionpad.train.pretrain import run_pretrain


def _events(run):
    ea = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    ea.Reload()
    return ea


def _assert_scalars_equal_metrics(ea, run):
    records = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    want = {}
    for r in records:
        for tag, v in tensorboard_log.scalar_items(r):
            want.setdefault(tag, []).append((r["step"], v))
    assert {"train/total", "train/img", "train/pc", "train/lr", "train/grad_norm", "train/elapsed_s"} <= set(want)
    assert set(ea.Tags()["scalars"]) >= set(want)
    for tag, values in want.items():
        got = [(e.step, e.value) for e in ea.Scalars(tag)]
        assert [s for s, _ in got] == [s for s, _ in values], tag
        for (_, a), (_, b) in zip(got, values):
            assert a == pytest.approx(b, rel=1e-6, abs=1e-12), tag  # events hold float32
    return records


def test_every_metric_preview_and_the_config_are_in_the_events(shards, tmp_path):
    run = tmp_path / "r"
    run_pretrain(cfg_for(4, ["preview_every=2"]), str(shards), str(run))
    ea = _events(run)
    records = _assert_scalars_equal_metrics(ea, run)
    assert len(records) == 4
    previews = sorted(p.name for p in (run / "previews").glob("*.png"))
    assert [e.step for e in ea.Images("preview")] == [1, 2, 4] and len(previews) == 3
    plugins = ea.PluginTagToContent("hparams")
    assert "_hparams_/experiment" in plugins and "_hparams_/session_start_info" in plugins
    assert "config/text_summary" in ea.Tags()["tensors"]


@pytest.mark.slow
def test_a_resumed_run_logs_each_step_once_and_evaluation_joins_the_events(shards, tmp_path):
    from visionpad.train.tasks.pretrain.evaluation import evaluate

    class Killed(Exception):
        pass

    def killed_after_3(step, total, record):  # logged step 3, its checkpoint would have come at step 4
        if step == 3:
            raise Killed

    run = tmp_path / "r"
    run_pretrain(cfg_for(5, ["ckpt_every=2", "preview_every=0"]), str(shards), str(run))
    with pytest.raises(Killed):  # the same folder again, overwritten: its earlier events go with its records
        run_pretrain(cfg_for(5, ["ckpt_every=2", "preview_every=0", "seed=1"]), str(shards), str(run),
                     overwrite=True, on_step=killed_after_3)
    run_pretrain(cfg_for(5, ["ckpt_every=2", "preview_every=0", "seed=1"]), str(shards), str(run), resume=True)
    _assert_scalars_equal_metrics(_events(run), run)  # steps 1-5 once each: step 3 of the killed part is purged
    res = evaluate(run / "checkpoints" / "last.pt", str(shards), split="mini_val", max_samples=1)
    ea = _events(run)
    got = ea.Scalars("eval/depth/mini_val/depth_lidar/metric/abs_rel")
    assert [e.step for e in got] == [5] and got[0].value == pytest.approx(res["depth_lidar"]["metric"]["abs_rel"])
    assert json.loads((run / "eval_depth_mini_val.json").read_text())["samples"] == 1


def test_without_the_package_or_with_it_off_there_is_no_event_file_and_one_notice(shards, tmp_path, monkeypatch,
                                                                                   caplog):
    import logging

    run_pretrain(cfg_for(1, ["tensorboard=false"]), str(shards), str(tmp_path / "off"))
    assert not (tmp_path / "off" / "tensorboard").exists()
    monkeypatch.setattr(tensorboard_log, "available", lambda: False)
    monkeypatch.setattr(tensorboard_log, "_NOTICED", set())
    with caplog.at_level(logging.WARNING, "visionpad.train.tensorboard_log"):
        run_pretrain(cfg_for(2), str(shards), str(tmp_path / "none"))
        run_pretrain(cfg_for(1), str(shards), str(tmp_path / "none2"))
    assert not (tmp_path / "none" / "tensorboard").exists() and (tmp_path / "none" / "metrics.jsonl").exists()
    notes = [r.getMessage() for r in caplog.records if "tensorboard is not installed" in r.getMessage()]
    assert len(notes) == 1 and "pip install visionpad[tensorboard]" in notes[0]
