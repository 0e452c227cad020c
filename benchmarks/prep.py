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


def io_limit(root: Path, files) -> float:
    t = time.perf_counter()
    for f in files:
        hashlib.sha256((root / f).read_bytes()).hexdigest()
    return len(files) / (time.perf_counter() - t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--no-upscale", action="store_true", help="keep the small synthetic JPEGs")
    ap.add_argument("--keep", default=None, help="reuse/keep the synthetic dataroot here")
    a = ap.parse_args()
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp()) / "synth"
    if not (root / "v1.0-mini").exists():
        generate(SynthOptions(out=str(root), scenes=a.scenes, seconds=a.seconds, width=a.width, height=a.height,
                              supersample=1, workers=2))
        if not a.no_upscale:
            upscale_to_nuscenes_size(root)
    import nuscenes.nuscenes  # noqa: F401  (the devkit's import time, ~2 s, is paid once per process)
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
    res = "1600x900 (re-encoded, nuScenes size)" if not a.no_upscale else f"{a.width}x{a.height}"
    print(f"data: {len(jpgs)} JPEGs at {res}, {mb:.1f} MB ({mb * 1024 / len(jpgs):.0f} KB each), {a.scenes} scenes, "
          "warm page cache; prep time includes loading the tables with the devkit\n")
    print("| workers | images | prep s | prep img/s | I/O limit img/s (read+sha256) | ratio |")
    print("|---|---|---|---|---|---|")
    for w, n, dt, rate, lim, r in rows:
        print(f"| {w} | {n} | {dt:.2f} | {rate:.0f} | {lim:.0f} | {r:.2f}x |")
    if not a.keep:
        shutil.rmtree(root.parent)


if __name__ == "__main__":
    main()
