"""torchrun's elastic agent changing the node set under a run (CPU, gloo): two agents on one machine act as two
nodes of ``--nnodes 1:2`` with c10d rendezvous; one is killed with kill -9 mid-run (the other re-forms the job on one
node and resumes from last.pt with the global batch kept by gradient accumulation), then a second agent joins again
(the job grows back to two nodes). Every step is in metrics.jsonl once and every sample of the epochs is consumed
exactly once over the whole run."""

from __future__ import annotations

import collections
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.train.test_cluster import _children, _wait_for as _wait
from tests.train.test_elastic_runs import ELASTIC, GB, RecordingTask
from visionpad.config import make_config
from visionpad.datasets import partition

ROOT = Path(__file__).resolve().parents[2]
EXTRA = ["subset=1.0", "epochs=2"]
PACE_S = 0.3  # each step held this long: the tiny model would finish before a membership change lands
# fast failure detection and re-forming for a test (docs/cluster.md: the settings that bound a membership change)
RDZV = "last_call_timeout=2,keep_alive_interval=1,keep_alive_max_attempt=3,join_timeout=120"


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _agent(port, host: bool, shards, out, logs, log_file):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1:2", "--nproc_per_node", "1",
           "--rdzv-backend", "c10d", "--rdzv-endpoint", f"127.0.0.1:{port}", "--rdzv-id", "visionpad-test",
           "--max-restarts", "3", "--rdzv-conf", f"is_host={'true' if host else 'false'},{RDZV}",
           "--monitor-interval", "0.5", "-m", "tests.train.elastic_worker", str(shards), str(out), str(logs),
           str(PACE_S), *EXTRA]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1",
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True)


def _consumed(logs: Path) -> dict:
    """{step: tokens} of the attempt that made each step count: the latest attempt (the one resumed from the latest
    checkpoint) among those that logged it; a step an attempt logged after the checkpoint it later died past was
    done again by the next one."""
    by_attempt = collections.defaultdict(lambda: collections.defaultdict(list))
    for f in logs.glob("*.jsonl"):
        for line in f.read_text().splitlines():
            r = json.loads(line)
            assert r["world"] * r["accumulation"] == GB, r  # the global batch, on any number of nodes
            by_attempt[(r["resumed_from"], r["world"])][r["step"]] += r["tokens"]
    steps = {}
    for key in sorted(by_attempt):  # later attempts resume from later checkpoints: they win
        steps.update(by_attempt[key])
    return steps


def _complete_records(path: Path) -> list[dict]:
    """The records of a metrics.jsonl that a live run is appending to: a line is read only once its newline is
    written, as a reader racing rank 0's write may see the start of a line without its end."""
    if not path.exists():
        return []
    return [json.loads(ln) for ln in path.read_text().split("\n")[:-1] if ln]


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the agents' workers through /proc")
def test_two_agents_shrink_and_grow_back(shards, tmp_path):
    out, logs = tmp_path / "run", tmp_path / "logs"
    logs.mkdir()
    port = _port()
    metrics = out / "metrics.jsonl"
    recs = lambda: _complete_records(metrics)
    files = [open(tmp_path / f"agent{i}.log", "w") for i in range(3)]
    a = _agent(port, True, shards, out, logs, files[0])
    b = _agent(port, False, shards, out, logs, files[1])
    b2 = None
    try:
        assert _wait(lambda: len(recs()) >= 4 and recs()[-1]["world_size"] == 2), "the two nodes never trained"
        workers = _children(b.pid)
        os.killpg(b.pid, signal.SIGKILL)  # the node is gone: its agent and its worker
        for w in workers:
            try:
                os.kill(w, signal.SIGKILL)
            except ProcessLookupError:
                pass
        t_kill, killed_after = time.time(), len(recs())
        assert _wait(lambda: recs() and recs()[-1]["world_size"] == 1), "the survivor never re-formed the job"
        shrink_s = time.time() - t_kill
        b2 = _agent(port, False, shards, out, logs, files[2])
        t_join, n1 = time.time(), len(recs())
        assert _wait(lambda: len(recs()) > n1 and recs()[-1]["world_size"] == 2), "the job never grew back"
        grow_s = time.time() - t_join
        assert a.wait(timeout=300) == 0 and b2.wait(timeout=300) == 0
    finally:
        for p in (a, b, b2):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        for f in files:
            f.close()
    worlds = [r["world_size"] for r in recs()]
    steps = [r["step"] for r in recs()]
    assert steps == list(range(1, len(steps) + 1))  # every step once, in order
    runs = [w for i, w in enumerate(worlds) if i == 0 or w != worlds[i - 1]]
    assert runs == [2, 1, 2], worlds
    # exactly-once consumption of both epochs' samples, in the order a one-process run would consume them
    ref = RecordingTask(str(shards), os.devnull).build_dataset(make_config("cpu-tiny", ELASTIC + EXTRA), 0, 1, GB)
    n = ref.num_samples
    expected = []
    for epoch in range(2):
        order = partition.epoch_order(n, 0, epoch, True)
        expected += [str(ref.src.meta.sample[ref.cur_rows[order[p % n]][0]])
                     for p in range(partition.epoch_length(n, GB))]
    consumed = _consumed(logs)
    assert sorted(consumed) == steps
    tokens = [t for s in steps for t in consumed[s]]
    assert collections.Counter(tokens) == collections.Counter(expected)
    attempts = sorted({json.loads(ln)["resumed_from"] for f in logs.glob("*.jsonl") for ln in f.read_text().splitlines()})
    print(f"membership: killed after step {killed_after}, attempts resumed from steps {attempts}; shrink re-formed "
          f"in {shrink_s:.1f} s, grow in {grow_s:.1f} s")
