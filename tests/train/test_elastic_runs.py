"""Training that survives a cluster changing under it (CPU, gloo): a 2-rank run killed with kill -9 resumes on 1
rank and on 3 ranks with the same global batch, consuming every sample of the epoch once over the whole run; a
preemption signal writes a checkpoint and stops, and the resumed run equals an uninterrupted one bit for bit."""

import collections
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest
import torch
import torch.multiprocessing as mp

from tests.train.test_pretrain import TINY
from visionpad.config import make_config
from visionpad.datasets import partition
from visionpad.train.recipe import EXIT_PREEMPTED, Preempted, run_training
from visionpad.train.tasks.pretrain.task import PretrainTask

GB = 6
ELASTIC = TINY + ["train_split=all", "anchor=sweeps", "subset=0.34", f"global_batch={GB}", "batch_size=1",
                  "ckpt_every=2", "preview_every=0", "schedule_steps=0", "epochs=1", "use_velocity=false"]


class RecordingTask(PretrainTask):
    """Pre-training that writes the sample tokens of every optimizer step of its rank to a file."""

    def __init__(self, shards, log):
        super().__init__(shards)
        self.log, self.tokens = log, []

    def losses(self, net, batch):
        self.tokens += batch["sample_token"]
        return super().losses(net, batch)

    def on_step(self, step, total, record):
        with open(self.log, "a") as f:
            f.write(json.dumps({"step": step, "tokens": self.tokens, "world": record["world_size"],
                                "accumulation": record["accumulation"]}) + "\n")
        self.tokens = []


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank, world, port, shards, out, logs, resume, kill_at):
    os.environ.update(WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    import torch.distributed as dist

    task = RecordingTask(shards, f"{logs}/rank{rank}.jsonl")

    def on_step(step, total, record):
        task.on_step(step, total, record)
        if step == kill_at and rank == 0:
            os.kill(os.getpid(), signal.SIGKILL)  # after step 3 was logged; last.pt is step 2's

    run_training(make_config("cpu-tiny", ELASTIC + ["threads=1"]), task, out, resume=resume, on_step=on_step)
    dist.barrier()
    dist.destroy_process_group()


def _spawn(world, shards, out, logs, resume=False, kill_at=None):
    ctx = mp.start_processes(_rank, args=(world, _port(), str(shards), str(out), str(logs), resume, kill_at),
                             nprocs=world, join=False, start_method="spawn")
    try:
        while not ctx.join(timeout=300):
            pass
        return True
    except mp.ProcessExitedException:
        for p in ctx.processes:
            if p.is_alive():
                p.kill()
        return False


def _steps(logs):
    """{step: (tokens of all ranks, world, accumulation)} of a run's part."""
    out = {}
    for f in sorted(logs.glob("rank*.jsonl")):
        for line in f.read_text().splitlines():
            r = json.loads(line)
            toks, world, acc = out.get(r["step"], ([], r["world"], r["accumulation"]))
            out[r["step"]] = (toks + r["tokens"], world, acc)
    return out


@pytest.mark.slow
def test_a_killed_two_rank_run_resumes_on_one_and_on_three_ranks(shards, tmp_path):
    out, logs = tmp_path / "run", tmp_path / "logs2"
    logs.mkdir()
    assert not _spawn(2, shards, out, logs, kill_at=3)  # rank 0 killed with kill -9
    first = _steps(logs)
    from visionpad.train.checkpoint import load_checkpoint

    ck = load_checkpoint(out / "checkpoints" / "last.pt")
    assert ck["step"] == 2 and ck["data"]["global_consumed"] == 2 * GB and ck["data"]["world_size"] == 2
    assert sorted(first) == [1, 2, 3] and all(w == 2 and a == GB // 2 for _, w, a in first.values())
    ref = RecordingTask(str(shards), os.devnull).build_dataset(make_config("cpu-tiny", ELASTIC), 0, 1, GB)
    n = ref.num_samples
    order = partition.epoch_order(n, 0, 0, True)
    epoch = [str(ref.src.meta.sample[ref.cur_rows[order[p % n]][0]]) for p in range(partition.epoch_length(n, GB))]
    assert len(epoch) // GB >= 4
    for world in (1, 3):
        run, part = tmp_path / f"run{world}", tmp_path / f"logs{world}"
        shutil.copytree(out, run)
        part.mkdir()
        if world == 1:
            task = RecordingTask(str(shards), part / "rank0.jsonl")
            run_training(make_config("cpu-tiny", ELASTIC), task, run, resume=True, on_step=task.on_step)
        else:
            assert _spawn(3, shards, run, part, resume=True)
        second = _steps(part)
        assert sorted(second) == list(range(3, len(epoch) // GB + 1))
        assert all(w == world and w * a == GB for _, w, a in second.values())  # the same global batch
        tokens = [t for s in (1, 2) for t in first[s][0]] + [t for s in sorted(second) for t in second[s][0]]
        assert collections.Counter(tokens) == collections.Counter(epoch), world  # no sample lost, none repeated
        recs = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
        assert [r["step"] for r in recs] == list(range(1, len(epoch) // GB + 1))
        assert [r["world_size"] for r in recs] == [2, 2] + [world] * (len(recs) - 2)


@pytest.mark.slow
def test_resume_on_a_number_of_ranks_that_does_not_divide_the_global_batch_is_refused(shards, tmp_path):
    from visionpad.train.checkpoint import ResumeError
    from visionpad.train.recipe import Recipe

    r = Recipe(make_config("cpu-tiny", ELASTIC), PretrainTask(str(shards)), tmp_path / "run")
    r.rank, r.world, r.device = 0, 4, torch.device("cpu")  # a checkpoint of global batch 6 met by 4 ranks
    with pytest.raises(ResumeError, match=r"cannot run on 4 rank\(s\): the checkpoint's global batch 6 is not a "
                                          r"multiple of 4 rank\(s\) x batch_size 1"):
        r._build_dataset({"data": {"global_batch": 6, "world_size": 2}})


@pytest.mark.slow
def test_a_preemption_signal_checkpoints_and_the_resumed_run_equals_an_uninterrupted_one(shards, tmp_path):
    cfg = make_config("cpu-tiny", TINY + ["max_steps=5", "ckpt_every=0", "preview_every=0"])
    whole = run_training(cfg, PretrainTask(str(shards)), tmp_path / "whole")

    def preempt_at_2(step, total, record):
        if step == 2:  # the scheduler's warning, twice: the second arrives while the step and the save run
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGUSR1)

    with pytest.raises(Preempted, match=r"stopped by SIG(TERM|USR1) after step 2: .*last.pt is written"):
        run_training(cfg, PretrainTask(str(shards)), tmp_path / "cut", on_step=preempt_at_2)
    from visionpad.train.checkpoint import load_checkpoint

    assert load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["step"] == 2  # ckpt_every=0: the signal's
    assert not hasattr(signal.getsignal(signal.SIGTERM), "__self__")  # the run's handler is gone again
    resumed = run_training(cfg, PretrainTask(str(shards)), tmp_path / "cut", resume="auto")
    assert resumed["resumed_from"] == 2 and resumed["param_checksum"] == whole["param_checksum"]
    a = load_checkpoint(tmp_path / "whole" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "cut" / "checkpoints" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def _cli(out, shards, *extra):
    return [sys.executable, "-m", "visionpad.cli.main", "pretrain", "--shards", str(shards), "--out", str(out),
            "--threads", "1", *extra, *TINY, "preview_every=0", "schedule_steps=40"]


@pytest.mark.slow
def test_the_cli_exits_75_on_sigterm_and_resume_auto_finishes(shards, tmp_path):
    out = tmp_path / "run"
    p = subprocess.Popen(_cli(out, shards, "--max-steps", "40"), stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (metrics.exists() and metrics.read_text().count("\n") >= 2):
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == EXIT_PREEMPTED, err[-500:]
    assert "preempted: stopped by SIGTERM" in err and "--resume" in err
    from visionpad.train.checkpoint import load_checkpoint

    done = load_checkpoint(out / "checkpoints" / "last.pt")["step"]
    assert 2 <= done < 40 and metrics.read_text().count("\n") == done
    r = subprocess.run(_cli(out, shards, "--max-steps", "40", "--resume", "auto"), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-500:]
    assert [json.loads(ln)["step"] for ln in metrics.read_text().splitlines()] == list(range(1, 41))
