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
  samples: current + adjacent frames of every camera).

    python -m benchmarks.real_bytes --work runs/real_bytes --fraction 0.01 [--fraction 0.1] [--remove-world]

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
LOADER_SAMPLES = 12     # pre-training samples timed per preset (after 2 warm-up samples)


def files_under(root: Path) -> list[str]:
    return [str(p) for p in root.rglob("*") if p.is_file()]


def timed(cmd: list[str], env=None) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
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
    evict(world_files)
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

    evict(files_under(shards))
    total = sum(f.bytes for _, _, f in read_index(shards).files())
    t = time.perf_counter()
    assert verify(shards) == []
    s = time.perf_counter() - t
    cores = os.cpu_count() or 1
    return {"verify_s": s, "verify_GB_s": total / 1e9 / s, "sha256_limit_GB_s": sha_limit(min(total, 4 << 30), cores)}


def first_step(work: Path, shards: Path, verify_at: str, cold: bool) -> float:
    cache = work / f"cache-{verify_at}"
    if cold:
        shutil.rmtree(cache, ignore_errors=True)
        evict(files_under(shards))
    env = {**os.environ, "VISIONPAD_CACHE": str(cache)}
    out = work / f"pt-{verify_at}"
    shutil.rmtree(out, ignore_errors=True)
    return timed([PY, "-m", "visionpad.cli.main", "pretrain", "--shards", str(shards), "--out", str(out), *STEP,
                  f"verify_at={verify_at}"], env)


LOADER = """
import json, sys, time
import torch
torch.set_num_threads(1)
from visionpad.config import make_config
from visionpad.train import build
cfg = make_config(sys.argv[2], ["train_split=all"])
ds = build.dataset(cfg, sys.argv[1], "train")
it = iter(ds)
for _ in range(2):
    next(it)
t = time.perf_counter()
for _ in range(int(sys.argv[3])):
    next(it)
print(json.dumps({"samples_s": int(sys.argv[3]) / (time.perf_counter() - t), "images": len(ds.channels)}))
"""


def loader(shards: Path, preset: str) -> float:
    p = subprocess.run([PY, "-c", LOADER, str(shards), preset, str(LOADER_SAMPLES)], check=True, capture_output=True,
                       text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return json.loads(p.stdout.strip().splitlines()[-1])["samples_s"]


def measure(work: Path, fraction: float) -> dict:
    work = work / f"{fraction:g}"
    work.mkdir(parents=True, exist_ok=True)
    root = world(work, fraction)
    r = {"fraction": fraction, **prep(work, root)}
    shards = work / "shards"
    r.update(verify_cold(shards))
    for verify_at in ("first-read", "open"):
        r[f"first_step_cold_{verify_at}_s"] = first_step(work, shards, verify_at, cold=True)
        r[f"first_step_warm_{verify_at}_s"] = first_step(work, shards, verify_at, cold=False)
    for preset in ("light", "paper"):
        r[f"loader_{preset}_samples_s"] = loader(shards, preset)
    return r


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", default="runs/real_bytes")
    ap.add_argument("--fraction", type=float, action="append", required=True)
    ap.add_argument("--remove-world", action="store_true", help="remove each world after measuring (disk)")
    a = ap.parse_args(argv)
    print(f"machine: {machine()}")
    for f in a.fraction:
        r = measure(Path(a.work), f)
        print(json.dumps(r))
        (Path(a.work) / f"{f:g}" / "result.json").write_text(json.dumps(r, indent=1) + "\n")
        if a.remove_world:
            shutil.rmtree(Path(a.work) / f"{f:g}" / "world", ignore_errors=True)


if __name__ == "__main__":
    main()
