"""prep throughput against the I/O limit measured in the same run (results: benchmarks/results/data.md).

I/O limit = reading and sha256-hashing the same JPEG files (what any converter must at least do),
one file after another as the issue defines it, and also with 2 threads (a stricter bound on two
cores). "write floor" = read + hash + write the same bytes to one file + fsync, one thread: what a
converter that writes its output costs at the least without overlapping anything. "durable write" =
writing the same number of bytes (already in memory) to one file + fsync and nothing else: no
converter that must make its output durable (the project's rule: temp + fsync + rename) can be faster,
so limit / durable write is the best ratio this disk allows even with perfect overlap ("ceiling").
"prep, no fsync" runs the same prep with fsync/fdatasync replaced by no-ops (a diagnostic only, never
an option): it shows what the converter costs when the disk's write-back is taken out.
Both page-cache states are measured: warm (files just read) and cold (evicted with
posix_fadvise(DONTNEED) before every measured pass; nuScenes trainval is far larger than RAM, so
cold is what a real conversion sees). Each figure is the median of --reps passes.
  python -m benchmarks.prep [--scenes 4 --seconds 4 --reps 3]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import statistics
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from benchmarks.common import machine

from visionpad.prep import PrepOptions, run_prep
from visionpad.synth import SynthOptions, generate


def upscale_to_nuscenes_size(root: Path, version="v1.0-mini", size=(1600, 900), quality=90) -> None:
    """Re-encode every camera JPEG at the real nuScenes size (~100-200 KB each) and update the tables
    (sample_data width/height, calibrated_sensor intrinsics via scale_K), so I/O is realistic."""
    import json

    import cv2
    import numpy as np

    from visionpad.geometry.camera import scale_K

    sd = json.loads((root / version / "sample_data.json").read_text())
    cs = json.loads((root / version / "calibrated_sensor.json").read_text())
    scale = {}
    for r in sd:
        if r["fileformat"] != "jpg":
            continue
        p = root / r["filename"]
        img = cv2.imdecode(np.frombuffer(p.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
        scale[r["calibrated_sensor_token"]] = (size[0] / r["width"], size[1] / r["height"])
        big = cv2.resize(img, size, interpolation=cv2.INTER_CUBIC)
        noise = np.random.default_rng(len(r["token"]) + r["timestamp"] % 997).integers(0, 12, big.shape, dtype=np.uint8)
        p.write_bytes(cv2.imencode(".jpg", cv2.add(big, noise), [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes())
        r["width"], r["height"] = size
    for c in cs:
        if c["token"] in scale and c["camera_intrinsic"]:
            c["camera_intrinsic"] = scale_K(np.array(c["camera_intrinsic"]), *scale[c["token"]]).tolist()
    (root / version / "sample_data.json").write_text(json.dumps(sd))
    (root / version / "calibrated_sensor.json").write_text(json.dumps(cs))


def evict(paths) -> None:
    """Drop the files' clean pages from the page cache (no root needed)."""
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def _read_hash(path) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def io_limit(files, threads: int) -> float:
    t = time.perf_counter()
    if threads == 1:
        for f in files:
            _read_hash(f)
    else:
        with ThreadPoolExecutor(threads) as ex:
            list(ex.map(_read_hash, files))
    return time.perf_counter() - t


def write_floor(files) -> float:
    d = Path(tempfile.mkdtemp())
    t = time.perf_counter()
    h = hashlib.sha256()
    with open(d / "out.bin", "wb") as o:
        for f in files:
            b = Path(f).read_bytes()
            h.update(b)
            o.write(b)
        o.flush()
        os.fsync(o.fileno())
    dt = time.perf_counter() - t
    shutil.rmtree(d)
    return dt


def durable_write(nbytes: int) -> float:
    buf = os.urandom(16 << 20)
    d = Path(tempfile.mkdtemp())
    t = time.perf_counter()
    fd = os.open(d / "out.bin", os.O_WRONLY | os.O_CREAT, 0o644)
    left = nbytes
    while left > 0:
        left -= os.write(fd, memoryview(buf)[:min(left, len(buf))])
    os.fsync(fd)
    os.close(fd)
    dt = time.perf_counter() - t
    shutil.rmtree(d)
    return dt


def prep_no_fsync(root: Path, shard_mb: float) -> float:
    import visionpad.prep.hashing_sink as streaming

    real = os.fsync, streaming._datasync
    os.fsync = streaming._datasync = lambda fd: None
    try:
        return prep_seconds(root, 1, shard_mb)
    finally:
        os.fsync, streaming._datasync = real


def prep_seconds(root: Path, workers: int, shard_mb: float) -> float:
    out = Path(tempfile.mkdtemp()) / "shards"
    t = time.perf_counter()
    run_prep(PrepOptions(dataroot=str(root), out=str(out), workers=workers, shard_size_mb=shard_mb))
    dt = time.perf_counter() - t
    shutil.rmtree(out.parent)
    return dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--no-upscale", action="store_true", help="keep the small synthetic JPEGs")
    ap.add_argument("--keep", default=None, help="reuse/keep the synthetic dataroot here")
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp()) / "synth"
    if not (root / "v1.0-mini").exists():
        generate(SynthOptions(out=str(root), scenes=a.scenes, seconds=a.seconds, width=a.width, height=a.height,
                              supersample=1, occ3d=False, workers=2))
        if not a.no_upscale:
            upscale_to_nuscenes_size(root)
    import nuscenes.nuscenes  # noqa: F401  (the devkit's import time, ~2 s, is paid once per process)
    jpgs = sorted(str(p) for p in root.rglob("*.jpg"))
    every_file = [str(p) for p in root.rglob("*") if p.is_file()]
    nbytes = sum(Path(f).stat().st_size for f in every_file if "/samples/" in f or "/sweeps/" in f)
    mb = sum(Path(f).stat().st_size for f in jpgs) / 2**20
    shard_mb = mb / 4
    prep_seconds(root, 1, shard_mb)  # warm-up: imports, arenas, thread pools
    results = {}
    for cache in ("warm", "cold"):
        runs = {k: [] for k in ("lim1", "lim2", "floor", "durable", "prep1", "prep2", "nosync")}
        for _ in range(a.reps):
            for key, fn in (("lim1", lambda: io_limit(jpgs, 1)), ("lim2", lambda: io_limit(jpgs, 2)),
                            ("floor", lambda: write_floor(jpgs)), ("prep1", lambda: prep_seconds(root, 1, shard_mb)),
                            ("prep2", lambda: prep_seconds(root, 2, shard_mb)),
                            ("durable", lambda: durable_write(nbytes)), ("nosync", lambda: prep_no_fsync(root, shard_mb))):
                if cache == "cold":
                    evict(every_file)  # the tables too: a real run reads them from disk
                else:
                    io_limit(jpgs, 2)
                runs[key].append(fn())
        results[cache] = {k: statistics.median(v) for k, v in runs.items()}
    n = len(jpgs)
    print(f"machine: {machine()}")
    res = "1600x900 (re-encoded, nuScenes size)" if not a.no_upscale else f"{a.width}x{a.height}"
    print(f"data: {n} JPEGs at {res}, {mb:.1f} MB ({mb * 1024 / n:.0f} KB each), {a.scenes} scenes, 4 shards; "
          f"median of {a.reps}; prep time includes loading the tables with the devkit, the scan and the index\n")
    print("| page cache | I/O limit 1 thr img/s | I/O limit 2 thr img/s | write floor img/s | durable write s "
          "| ceiling (limit / durable write) | prep 1 worker img/s | ratio (1 thr / 2 thr / floor) "
          "| prep 2 workers img/s | ratio (1 thr / 2 thr / floor) | prep 1 worker, no fsync: ratio to 1 thr |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for cache, r in results.items():
        cells = [cache, f"{n / r['lim1']:.0f}", f"{n / r['lim2']:.0f}", f"{n / r['floor']:.0f}",
                 f"{r['durable']:.3f}", f"{min(1.0, r['lim1'] / r['durable']):.2f}x"]
        for w in ("prep1", "prep2"):
            cells += [f"{n / r[w]:.0f}", f"{r['lim1'] / r[w]:.2f}x / {r['lim2'] / r[w]:.2f}x / {r['floor'] / r[w]:.2f}x"]
        cells.append(f"{r['lim1'] / r['nosync']:.2f}x")
        print("| " + " | ".join(cells) + " |")
    print(f"\ndurable write = {nbytes / 2**20:.0f} MB (every file under samples/ and sweeps/, what the shards hold)")
    if not a.keep:
        shutil.rmtree(root.parent)


if __name__ == "__main__":
    main()
