"""Costs at nuScenes trainval's real bytes: a placeholder world whose camera files are real-size JPEGs
(``visionpad synth --placeholder-images real``: ~150 KB each at 1600x900, synth.real_bytes) at a fraction of trainval,
then, each in a fresh process with the world's or the shards' pages evicted from the page cache first (cold):

* prep (``--workers 2``): images/s and MB/s against the disk's durable-write MB/s (the same bytes' worth of a
  sample written and fsynced, ``benchmarks.prep.durable_write``);
* ``shards verify`` (every core): GB/s against sha256's limit on this CPU (bytes in memory, every core);
* time to the first training step on a fresh node (a new ``$VISIONPAD_CACHE``: no verdicts, no metadata; shards
  cold): ``visionpad pretrain --max-steps 1`` from the process start to its exit (imports, start-up, first batch,
  one step, the final checkpoint), with ``verify_at=first-read`` (the default) and ``verify_at=open`` (every file
  hashed before the first step, as before), and again warm (verdicts and metadata kept, pages cached);
* the loader's samples/s on one core at the ``light`` and ``paper`` input sizes with the reduced decode (pre-training
  samples: current + adjacent frames of every camera), warm (shards read into the page cache first) when they are
  small, else cold;
* with ``--baseline-python``, the first step and the loader of another version (the previous main) beside these.

    python -m benchmarks.real_bytes --work runs/real_bytes --fraction 0.01 [--fraction 0.1] [--remove-world] \
        [--baseline-python OTHER/bin/python]

The world and its shards are kept under WORK/<fraction>/ and reused (the world is written once).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.common import machine
from benchmarks.prep import durable_write, evict
from benchmarks.verify import sha_limit

TRAINVAL_SCENES = 850
SCENE_SECONDS = 20.0
PY = sys.executable
STEP = ["--max-steps", "1", "--threads", "2", "train_split=all", "preview_every=0", "eval_every=0", "ckpt_every=0",
        "log_every=1", "tensorboard=false"]
LOADER_SAMPLES = 24     # pre-training samples timed per preset (after 2 warm-up samples)
WARM_LOADER_MAX_GB = 8  # shards this small are read into the page cache before the loader is timed (warm); larger
                        # ones are timed cold (this machine's 23 GiB cannot be relied on to hold them)


def files_under(root: Path) -> list[str]:
    return [str(p) for p in root.rglob("*") if p.is_file()]


def drop_from_cache(paths) -> None:
    """Written back, then dropped from the page cache (only clean pages can be dropped): these files' pages only
    (the interpreter, torch and the other libraries stay cached, as on a node that has run anything before)."""
    os.sync()
    evict(paths)


def timed(cmd: list[str], env=None, cwd=None) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def world(work: Path, fraction: float) -> Path:
    root = work / "world"
    if not (root / "v1.0-trainval" / "sample_data.json").exists():
        shutil.rmtree(root, ignore_errors=True)
        n = max(2, round(TRAINVAL_SCENES * fraction))
        s = timed([PY, "-m", "visionpad.cli.main", "synth", "--out", str(root), "--version", "v1.0-trainval",
                   "--scenes", str(n), "--seconds", str(SCENE_SECONDS), "--width", "1600", "--height", "900",
                   "--placeholder-images", "real", "--workers", "2"])
        (work / "synth_seconds.txt").write_text(f"{s:.1f}\n")
    return root


def prep(work: Path, root: Path) -> dict:
    out = work / "shards"
    shutil.rmtree(out, ignore_errors=True)
    world_files = files_under(root)
    drop_from_cache(world_files)
    s = timed([PY, "-m", "visionpad.cli.main", "prep", "--dataroot", str(root), "--version", "v1.0-trainval", "--out",
               str(out), "--workers", "2"])
    idx = json.loads((out / "index.json").read_text())
    images = sum(sh["files"]["cams"]["rows"] for sh in idx["shards"])
    shard_bytes = sum(f["bytes"] for sh in idx["shards"] for f in sh["files"].values())
    sample = min(shard_bytes, 2 << 30)
    disk = sample / durable_write(sample) / 1e6
    return {"images": images, "shards": len(idx["shards"]), "shard_GB": shard_bytes / 1e9,
            "world_GB": sum(os.path.getsize(f) for f in world_files) / 1e9, "prep_s": s, "prep_images_s": images / s,
            "prep_MB_s": shard_bytes / 1e6 / s, "disk_durable_MB_s": disk}


def verify_cold(shards: Path) -> dict:
    from visionpad.shards.index import read_index
    from visionpad.shards.verify import verify

    drop_from_cache(files_under(shards))
    total = sum(f.bytes for _, _, f in read_index(shards).files())
    t = time.perf_counter()
    assert verify(shards) == []
    s = time.perf_counter() - t
    cores = os.cpu_count() or 1
    return {"verify_s": s, "verify_GB_s": total / 1e9 / s, "sha256_limit_GB_s": sha_limit(min(total, 4 << 30), cores)}


def first_step(work: Path, shards: Path, verify_at: str | None, cold: bool, py: str = PY) -> float:
    """Seconds to the end of one pre-training step; ``verify_at`` None: ``py`` is another version's interpreter
    (the previous main, which has no such key)."""
    name = verify_at or "baseline"
    cache = (work / f"cache-{name}").resolve()
    if cold:
        shutil.rmtree(cache, ignore_errors=True)
        drop_from_cache(files_under(shards))
    env = {**os.environ, "VISIONPAD_CACHE": str(cache)}
    if py != PY:   # its own compiled-rasterizer cache: two versions sharing one would rebuild it for each other
        env["VISIONPAD_EXT_CACHE"] = str((work / "ext-baseline").resolve())
    out = work / f"pt-{name}"
    shutil.rmtree(out, ignore_errors=True)
    # run from WORK: another version's interpreter must import its own package, not this checkout's
    return timed([py, "-m", "visionpad.cli.main", "pretrain", "--shards", str(shards.resolve()), "--out",
                  str(out.resolve()), *STEP, *([f"verify_at={verify_at}"] if verify_at else [])], env, cwd=work)


LOADER = """
import json, sys, time
import torch
torch.set_num_threads(1)
from visionpad.config import make_config
from visionpad.train import build
cfg = make_config(sys.argv[2], ["train_split=all", *sys.argv[4:]])
ds = build.dataset(cfg, sys.argv[1], "train")
it = iter(ds)
for _ in range(2):
    next(it)
t = time.perf_counter()
for _ in range(int(sys.argv[3])):
    next(it)
print(json.dumps({"samples_s": int(sys.argv[3]) / (time.perf_counter() - t), "images": len(ds.channels)}))
"""


def loader(shards: Path, preset: str, cold: bool, py: str, cache: Path) -> float:
    """One process, one thread: pre-training samples/s after 2 warm-up samples, the shards dropped from the page cache
    first (``cold``) or read into it (warm); ``cache``: the ``$VISIONPAD_CACHE`` of that version's first-step runs,
    so that the timed window reads already-verified shards (the steady state), not their first hashing."""
    files = files_under(shards)
    if cold:
        drop_from_cache(files)
    else:
        for f in files:
            with open(f, "rb") as fh:
                while fh.read(16 << 20):
                    pass
    # every file verified before the timed window (the steady state; the previous main verifies at start-up)
    steady = ["verify_at=open"] if py == PY else []
    p = subprocess.run([py, "-c", LOADER, str(shards.resolve()), preset, str(LOADER_SAMPLES), *steady], check=True,
                       capture_output=True, text=True, cwd=shards.parent,
                       env={**os.environ, "OMP_NUM_THREADS": "1", "VISIONPAD_CACHE": str(cache.resolve())})
    return json.loads(p.stdout.strip().splitlines()[-1])["samples_s"]


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2] if len(xs) % 2 else (xs[len(xs) // 2 - 1] + xs[len(xs) // 2]) / 2


def compare(work: Path, shards: Path, baseline: str | None, rounds: int) -> dict:
    """The first step (cold, then warm) and the loader, this version and the baseline alternating, ``rounds``
    times: medians and every value (the cold figures of this VM's disk vary from run to run)."""
    runs = [("first-read", PY, "first-read"), ("open", PY, "open")] + ([(None, baseline, "baseline")] if baseline else [])
    warm = sum(os.path.getsize(f) for f in files_under(shards)) / 1e9 < WARM_LOADER_MAX_GB
    got: dict = {}
    if baseline:   # the baseline's compiled rasterizer built before anything is timed
        first_step(work, shards, None, False, baseline)
    for _ in range(rounds):
        for verify_at, py, name in runs:
            got.setdefault(f"first_step_cold_{name}_s", []).append(first_step(work, shards, verify_at, True, py))
            got.setdefault(f"first_step_warm_{name}_s", []).append(first_step(work, shards, verify_at, False, py))
        for preset in ("light", "paper"):
            for verify_at, py, name in runs:
                if verify_at == "open":
                    continue
                key = f"loader_{preset}_{'ours' if verify_at else 'baseline'}_{'warm' if warm else 'cold'}_samples_s"
                got.setdefault(key, []).append(loader(shards, preset, not warm, py, work / f"cache-{name}"))
    return {**{k: median(v) for k, v in got.items()}, "all": got}


def measure(work: Path, fraction: float, baseline: str | None, rounds: int = 0) -> dict:
    work = work / f"{fraction:g}"
    work.mkdir(parents=True, exist_ok=True)
    root = world(work, fraction)
    r = {"fraction": fraction, **prep(work, root)}
    shards = work / "shards"
    r.update(verify_cold(shards))
    if rounds:
        r.update(compare(work, shards, baseline, rounds))
        return r
    runs = [("first-read", PY), ("open", PY)] + ([(None, baseline)] if baseline else [])
    for verify_at, py in runs:
        name = verify_at or "baseline"
        r[f"first_step_cold_{name}_s"] = first_step(work, shards, verify_at, cold=True, py=py)
        r[f"first_step_warm_{name}_s"] = first_step(work, shards, verify_at, cold=False, py=py)
    warm = r["shard_GB"] < WARM_LOADER_MAX_GB
    for preset in ("light", "paper"):
        for name, py, cache in [("ours", PY, "first-read")] + ([("baseline", baseline, "baseline")] if baseline else []):
            r[f"loader_{preset}_{name}_{'warm' if warm else 'cold'}_samples_s"] = loader(
                shards, preset, not warm, py, work / f"cache-{cache}")
    return r


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", default="runs/real_bytes")
    ap.add_argument("--fraction", type=float, action="append", required=True)
    ap.add_argument("--remove-world", action="store_true", help="remove each world after measuring (disk)")
    ap.add_argument("--rounds", type=int, default=0,
                    help="alternate this version and the baseline this many times for the first step and the loader "
                         "(medians); 0: once each, in turn")
    ap.add_argument("--compare-only", action="store_true", help="the existing world and shards: only --rounds")
    ap.add_argument("--baseline-python", default=None,
                    help="the interpreter of another version (the previous main installed from its wheel): its first "
                         "step and loader beside this version's")
    a = ap.parse_args(argv)
    print(f"machine: {machine()}")
    for f in a.fraction:
        if a.compare_only:
            w = Path(a.work) / f"{f:g}"
            r = {"fraction": f, **compare(w, w / "shards", a.baseline_python, max(1, a.rounds))}
        else:
            r = measure(Path(a.work), f, a.baseline_python, a.rounds)
        print(json.dumps(r))
        name = "compare.json" if a.compare_only else "result.json"
        (Path(a.work) / f"{f:g}" / name).write_text(json.dumps(r, indent=1) + "\n")
        if a.remove_world:
            shutil.rmtree(Path(a.work) / f"{f:g}" / "world", ignore_errors=True)


if __name__ == "__main__":
    main()
