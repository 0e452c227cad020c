"""prep throughput against the I/O limit measured in the same run (results: RESULTS.md).

I/O limit = reading and sha256-hashing the same JPEG files (what any converter must at least do).
  python benchmarks/prep.py [--scenes 3 --seconds 4 --width 320 --height 180]
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402

from visionpad.prep import PrepOptions, run_prep  # noqa: E402
from visionpad.synth import SynthOptions, generate  # noqa: E402


def io_limit(root: Path, files) -> float:
    t = time.perf_counter()
    for f in files:
        hashlib.sha256((root / f).read_bytes()).hexdigest()
    return len(files) / (time.perf_counter() - t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--width", type=int, default=400)
    ap.add_argument("--height", type=int, default=225)
    ap.add_argument("--keep", default=None, help="reuse/keep the synthetic dataroot here")
    a = ap.parse_args()
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp()) / "synth"
    if not (root / "v1.0-mini").exists():
        generate(SynthOptions(out=str(root), scenes=a.scenes, seconds=a.seconds, width=a.width, height=a.height,
                              supersample=1, workers=2))
    jpgs = sorted(str(p.relative_to(root)) for p in root.rglob("*.jpg"))
    mb = sum((root / f).stat().st_size for f in jpgs) / 2**20
    rows = []
    for workers in (1, 2):
        lim = io_limit(root, jpgs)  # warm page cache, same as prep sees
        out = Path(tempfile.mkdtemp()) / "shards"
        t = time.perf_counter()
        s = run_prep(PrepOptions(dataroot=str(root), out=str(out), workers=workers, shard_size_mb=mb / 4))
        dt = time.perf_counter() - t
        rate = s["images"] / dt
        rows.append((workers, s["images"], dt, rate, lim, rate / lim))
        shutil.rmtree(out.parent)
    print(f"machine: {machine()}")
    print(f"data: {len(jpgs)} JPEGs at {a.width}x{a.height}, {mb:.1f} MB, {a.scenes} scenes (warm page cache)\n")
    print("| workers | images | prep s | prep img/s | I/O limit img/s (read+sha256) | ratio |")
    print("|---|---|---|---|---|---|")
    for w, n, dt, rate, lim, r in rows:
        print(f"| {w} | {n} | {dt:.2f} | {rate:.0f} | {lim:.0f} | {r:.2f}x |")
    if not a.keep:
        shutil.rmtree(root.parent)


if __name__ == "__main__":
    main()
