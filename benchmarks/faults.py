"""Fault probes: what the toolkit does when a run is killed or its files are damaged, repeated N times with random
kill times, byte positions and lengths (results: benchmarks/results/robustness.md, "Fault probes").

* kill -9 during ``prep``, then prep again: the shard folder must equal an uninterrupted run's (every sha256);
* kill -9 during ``pretrain``, then ``--resume`` (or ``--overwrite`` when no checkpoint was written yet) until it
  finishes: the final parameters must equal an uninterrupted run's, bit for bit;
* one flipped byte in a shard file, a truncated shard file or index.json, one flipped byte in a checkpoint, a
  truncated checkpoint: every command that reads it (``shards verify``, ``evaluate``, ``pretrain --resume``) must
  exit non-zero saying what is wrong in plain lines (``error: ...``; ``shards verify`` lists each problem) and
  no traceback. Exit 0 is a silent acceptance.

Every command runs as a user would run it: a fresh ``python -m visionpad.cli.main`` process.
  python -m benchmarks.faults [--n 5 --seed 0 --keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CLI = [sys.executable, "-m", "visionpad.cli.main"]
STEPS = 6
MODEL = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
         "vel_hidden=8", "gs_hidden=16", "warmup_steps=2", "log_every=1", "preview_every=1000", "ckpt_every=1",
         "schedule_steps=6"]
ENV = dict(os.environ, OMP_NUM_THREADS="1")  # one thread: deterministic and unaffected by a second job


def cli(*args, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=timeout, env=ENV)


def verdict(p: subprocess.CompletedProcess) -> str:
    """'error' (non-zero exit with the problem said in plain lines: ``error: ...``, or ``shards verify``'s list of
    problems), 'traceback', or 'accepted' (exit 0)."""
    if "Traceback (most recent call last)" in p.stderr:
        return "traceback"
    if p.returncode == 0:
        return "accepted"
    return "error" if p.stderr.strip() else "traceback"


def pretrain_args(shards, out, steps=STEPS):
    return ["pretrain", "--shards", shards, "--out", out, "--preset", "cpu-tiny", "--threads", "1",
            "--max-steps", steps] + MODEL


def shard_hashes(folder: Path) -> list:
    return [[f["sha256"] for f in sh["files"].values()] for sh in json.loads((folder / "index.json").read_text())["shards"]]


def final_params(run: Path) -> bytes:
    import torch

    from visionpad.train.checkpoint import load_checkpoint

    m = load_checkpoint(run / "checkpoints" / "last.pt")["model"]
    return b"".join(v.numpy().tobytes() for _, v in sorted(m.items()) if isinstance(v, torch.Tensor))


def kill_during(args, t_min, t_max, rng) -> float:
    p = subprocess.Popen(CLI + [str(a) for a in args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    t = rng.uniform(t_min, t_max)
    try:
        p.wait(timeout=t)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGKILL)
        p.wait()
    return t


def flip(path: Path, rng) -> None:
    data = bytearray(path.read_bytes())
    i = rng.randrange(len(data))
    data[i] ^= 1 << rng.randrange(8)
    path.write_bytes(bytes(data))


def truncate(path: Path, rng) -> None:
    size = path.stat().st_size
    os.truncate(path, rng.randrange(size))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", default=None, help="work folder to keep (default: a temp folder, removed)")
    a = ap.parse_args()
    rng = random.Random(a.seed)
    work = Path(a.keep or tempfile.mkdtemp(prefix="vp-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ["VISIONPAD_CACHE"] = ENV["VISIONPAD_CACHE"] = str(work / "cache")
    world, ref_shards, ref_run = work / "world", work / "ref-shards", work / "ref-run"
    t0 = time.time()
    if not world.exists():
        assert cli("synth", "--out", world, "--scenes", 6, "--seconds", 1.5, "--width", 64, "--height", 36,
                   "--no-occ3d").returncode == 0
    t = time.time()
    assert cli("prep", "--dataroot", world, "--out", ref_shards, "--shard-size-mb", 0.001).returncode == 0
    t_prep = time.time() - t
    t = time.time()
    assert cli(*pretrain_args(ref_shards, ref_run), "--overwrite").returncode == 0
    t_train = time.time() - t
    ref_h, ref_p = shard_hashes(ref_shards), final_params(ref_run)
    rows = []

    # kill -9 during prep, then prep again
    same = 0
    for i in range(a.n):
        out = work / f"prep-kill-{i}"
        shutil.rmtree(out, ignore_errors=True)
        kill_during(["prep", "--dataroot", world, "--out", out, "--shard-size-mb", 0.001], 0.5, t_prep, rng)
        p = cli("prep", "--dataroot", world, "--out", out, "--shard-size-mb", 0.001)
        same += p.returncode == 0 and shard_hashes(out) == ref_h
        shutil.rmtree(out)
    rows.append(("kill -9 during prep, prep again", a.n, "-", "-", "-", f"{same}/{a.n}"))

    # kill -9 during pretrain, then resume until done
    same = 0
    for i in range(a.n):
        out = work / f"train-kill-{i}"
        shutil.rmtree(out, ignore_errors=True)
        kill_during(pretrain_args(ref_shards, out), 2.0, t_train, rng)
        for _ in range(3):
            flag = "--resume" if (out / "checkpoints" / "last.pt").exists() else "--overwrite"
            if cli(*pretrain_args(ref_shards, out), flag).returncode == 0:
                break
        same += final_params(out) == ref_p
        shutil.rmtree(out)
    rows.append(("kill -9 during pretrain, --resume", a.n, "-", "-", "-", f"{same}/{a.n}"))

    ck = ref_run / "checkpoints" / "last.pt"

    def damaged_shards(damage, pick):
        counts = {"error": 0, "accepted": 0, "traceback": 0}
        for i in range(a.n):
            bad = work / "bad-shards"
            shutil.rmtree(bad, ignore_errors=True)
            shutil.copytree(ref_shards, bad)
            damage(pick(bad), rng)
            for p in (cli("shards", "verify", bad),
                      cli("evaluate", "--checkpoint", ck, "--shards", bad, "--max-samples", 2)):
                counts[verdict(p)] += 1
        return counts

    def an_arrow_file(folder):
        return rng.choice(sorted(folder.glob("shard-*.arrow")))

    for name, damage, pick in (("one flipped bit in a shard file", flip, an_arrow_file),
                               ("a truncated shard file", truncate, an_arrow_file),
                               ("a truncated index.json", truncate, lambda f: f / "index.json")):
        c = damaged_shards(damage, pick)
        rows.append((f"{name}: shards verify, evaluate", 2 * a.n, c["error"], c["accepted"], c["traceback"], "-"))

    for name, damage in (("one flipped bit in last.pt", flip), ("a truncated last.pt", truncate)):
        counts = {"error": 0, "accepted": 0, "traceback": 0}
        for i in range(a.n):
            run = work / "bad-run"
            shutil.rmtree(run, ignore_errors=True)
            shutil.copytree(ref_run, run)
            damage(run / "checkpoints" / "last.pt", rng)
            for p in (cli(*pretrain_args(ref_shards, run, STEPS + 1), "--resume"),
                      cli("evaluate", "--checkpoint", run / "checkpoints" / "last.pt", "--shards", ref_shards,
                          "--max-samples", 2)):
                counts[verdict(p)] += 1
        rows.append((f"{name}: pretrain --resume, evaluate", 2 * a.n, counts["error"], counts["accepted"],
                     counts["traceback"], "-"))

    from benchmarks.common import machine

    print(f"# fault probes, n={a.n}, seed={a.seed}; {machine()}; {time.time() - t0:.0f} s\n")
    print("| probe | runs | clear error, no traceback | silent acceptance | traceback | result identical |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(str(x) for x in r) + " |")
    if not a.keep:
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
