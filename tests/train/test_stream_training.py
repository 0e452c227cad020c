"""Pre-training on two streams of different rigs (the nuScenes six and an eight-camera ring) through the CLI's
--shards: it trains, a preempted run and a crashed one resume to the uninterrupted run's weights bit for bit, and a
resume with other streams is refused."""

from __future__ import annotations

import json
import os
import signal

import pytest
import torch

from tests.train.test_pretrain import TINY
from visionpad.config import make_config
from visionpad.train.checkpoint import load_checkpoint
from visionpad.train.recipe import Preempted, run_training
from visionpad.train.tasks.pretrain.task import PretrainTask

STREAMS = TINY + ["train_split=all", "ckpt_every=0", "preview_every=0", "batch_size=2", "eval_every=0"]


def _task(shards, ring_shards, repeat="0.5"):
    return PretrainTask([str(shards), f"{ring_shards}:{repeat}"])


@pytest.mark.slow
def test_two_rigs_pretrain_and_a_preempted_run_resumes_bit_for_bit(shards, ring_shards, tmp_path):
    cfg = make_config("cpu-tiny", STREAMS + ["max_steps=5"])
    seen = []

    class Watch(PretrainTask):
        def losses(self, net, batch):
            seen.append(batch["images"].shape[1])
            return super().losses(net, batch)

    whole = run_training(cfg, Watch([str(shards), f"{ring_shards}:0.5"]), tmp_path / "whole")
    assert set(seen) == {6, 8}                                       # both rigs trained, one per batch

    def preempt_at_2(step, total, record):
        if step == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(Preempted):
        run_training(cfg, _task(shards, ring_shards), tmp_path / "cut", on_step=preempt_at_2)
    assert load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["step"] == 2
    resumed = run_training(cfg, _task(shards, ring_shards), tmp_path / "cut", resume="auto")
    assert resumed["resumed_from"] == 2 and resumed["param_checksum"] == whole["param_checksum"]
    a = load_checkpoint(tmp_path / "whole" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    # a crash (no checkpoint written on the way out, as kill -9): the run continues from its last periodic checkpoint
    crash_cfg = make_config("cpu-tiny", STREAMS + ["max_steps=5", "ckpt_every=2"])

    def crash_at_3(step, total, record):
        if step == 3:
            raise KeyboardInterrupt("killed")

    with pytest.raises(KeyboardInterrupt):
        run_training(crash_cfg, _task(shards, ring_shards), tmp_path / "crashed", on_step=crash_at_3)
    assert load_checkpoint(tmp_path / "crashed" / "checkpoints" / "last.pt")["step"] == 2
    again = run_training(crash_cfg, _task(shards, ring_shards), tmp_path / "crashed", resume=True)
    assert again["resumed_from"] == 2 and again["param_checksum"] == whole["param_checksum"]
    streams = json.loads((tmp_path / "cut" / "scenes.json").read_text())["streams"]
    assert [s["shards"] for s in streams] == [str(shards), str(ring_shards)] and streams[1]["repeat"] == 0.5
    from visionpad.datasets.position import ResumeMismatch

    with pytest.raises(ResumeMismatch, match="another configuration"):
        # the ring stream at a full share: the saved position belongs to the half share
        run_training(make_config("cpu-tiny", STREAMS + ["max_steps=6"]), _task(shards, ring_shards, "1"),
                     tmp_path / "cut", resume=True)
