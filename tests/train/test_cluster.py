"""One run per folder (two starts: exactly one runs; a killed holder's lock is taken over), and torchrun's elastic
agent bringing a job back from its last checkpoint after a rank is killed."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.train.test_pretrain import TINY

ARGS = TINY + ["preview_every=0", "schedule_steps=12"]


def _pretrain(out, shards, *flags, overrides=()):
    return [sys.executable, "-m", "visionpad.cli.main", "pretrain", "--shards", str(shards), "--out", str(out),
            "--threads", "1", *flags, *ARGS, *overrides]


def _wait_for(cond, seconds=120):
    deadline = time.time() + seconds
    while time.time() < deadline:
        if cond():
            return True
        time.sleep(0.1)
    return False


@pytest.mark.slow
def test_two_starts_on_one_folder_run_exactly_once(shards, tmp_path):
    out = tmp_path / "run"
    a = subprocess.Popen(_pretrain(out, shards, "--max-steps", "8"), stderr=subprocess.PIPE, text=True)
    time.sleep(0.3)  # as a user who launches the same command twice, or a requeued job
    b = subprocess.Popen(_pretrain(out, shards, "--max-steps", "8"), stderr=subprocess.PIPE, text=True)
    (_, err_a), (_, err_b) = a.communicate(timeout=300), b.communicate(timeout=300)
    codes = sorted([a.returncode, b.returncode])
    assert codes == [0, 2], (err_a[-400:], err_b[-400:])
    refused = err_b if b.returncode == 2 else err_a
    line = [ln for ln in refused.splitlines() if ln.startswith("error: ")][-1]
    assert "is in use by pid" in line and "one run per folder" in line and str(a.pid if b.returncode else b.pid) in line
    steps = [json.loads(ln)["step"] for ln in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 9))  # one run's lines, not two interleaved


@pytest.mark.slow
def test_a_lock_left_by_a_killed_run_is_taken_over_with_a_notice(shards, tmp_path):
    out = tmp_path / "run"
    a = subprocess.Popen(_pretrain(out, shards, overrides=("ckpt_every=1", "schedule_steps=400")),
                         stderr=subprocess.DEVNULL)
    assert _wait_for(lambda: (out / "checkpoints" / "last.pt").exists())
    held = json.loads((out / ".lock").read_text())
    assert held["pid"] == a.pid
    a.send_signal(signal.SIGKILL)
    a.wait()
    r = subprocess.run(_pretrain(out, shards, "--max-steps", "6", "--resume", "auto",
                                 overrides=("ckpt_every=1", "schedule_steps=400")),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-500:]
    assert f"taking over the lock left by pid {a.pid}" in r.stderr
    assert (out / ".lock").read_text() == ""  # released at the end


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(p.name))
            except (OSError, ValueError, IndexError):
                pass
    return out


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds torchrun's workers through /proc")
def test_torchrun_max_restarts_brings_a_killed_rank_back_from_the_checkpoint(shards, tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "--max-restarts",
           "1", "-m", "visionpad.cli.main", "pretrain", "--shards", str(shards), "--out", str(out), "--threads", "1",
           "--max-steps", "12", *ARGS, "ckpt_every=2"]  # 12 steps of a 12-step schedule
    job = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.jsonl"
    assert _wait_for(lambda: metrics.exists() and metrics.read_text().count("\n") >= 5, 240)
    workers = _children(job.pid)
    assert len(workers) == 2
    os.kill(workers[1], signal.SIGKILL)  # a rank dies mid-run
    _, err = job.communicate(timeout=400)
    assert job.returncode == 0, err[-800:]
    assert "torchrun restart 1: continuing" in err
    steps = [json.loads(ln)["step"] for ln in metrics.read_text().splitlines()]
    assert steps == list(range(1, 13))  # every step once, in order: the restart continued from last.pt
    from visionpad.train.checkpoint import load_checkpoint

    assert load_checkpoint(out / "checkpoints" / "last.pt")["step"] == 12
