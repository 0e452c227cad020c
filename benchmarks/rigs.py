"""Other rigs' data paths against the nuScenes six, on the same images (results: benchmarks/results/data.md, "Rigs").

  loader  the six cameras at one size, against the same world with three cameras resized to 240x240 (the same
          pixel count per camera, another aspect: the mixed-size rule resizes them in the loader); samples/s of
          AdjacentFrameDataset with current + 2 adjacent frames, decoded in full and at the cpu-tiny input
  png     the same world with every camera image stored as PNG: prep time and shard bytes against the JPEG world,
          and how far the stored JPEG (quality 95) is from the PNG's pixels

  python -m benchmarks.rigs --dataroot D [--rounds 3]    (D: a nuScenes-rig synthetic world, e.g. 320x180)

Each round runs every arm once, in alternating order; the table gives the median round.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.common import machine

from visionpad.datasets import AdjacentFrameDataset
from visionpad.geometry.camera import scale_K
from visionpad.prep import PrepOptions, run_prep

RESIZED = ("CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
SQUARE = (240, 240)  # 57 600 pixels, as 320 x 180


def _copy(src: Path, dst: Path) -> tuple[list, dict, dict]:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("visionpad_gt", "gts"))
    v = dst / "v1.0-mini"
    sds = json.loads((v / "sample_data.json").read_text())
    cs = json.loads((v / "calibrated_sensor.json").read_text())
    sensor = {s["token"]: s["channel"] for s in json.loads((v / "sensor.json").read_text())}
    return sds, {c["token"]: c for c in cs}, sensor


def mixed_copy(src: Path, dst: Path) -> Path:
    """``src`` with RESIZED's images at SQUARE (K scaled per axis)."""
    sds, cs, sensor = _copy(src, dst)
    for c in cs.values():
        if sensor[c["sensor_token"]] in RESIZED and c["camera_intrinsic"]:
            c["camera_intrinsic"] = scale_K(np.array(c["camera_intrinsic"]), SQUARE[0] / 320, SQUARE[1] / 180).tolist()
    for sd in sds:
        if sensor[cs[sd["calibrated_sensor_token"]]["sensor_token"]] in RESIZED:
            img = cv2.imread(str(dst / sd["filename"]))
            sd["width"], sd["height"] = SQUARE
            cv2.imwrite(str(dst / sd["filename"]), cv2.resize(img, SQUARE, interpolation=cv2.INTER_AREA),
                        [cv2.IMWRITE_JPEG_QUALITY, 92])
    (dst / "v1.0-mini" / "sample_data.json").write_text(json.dumps(sds))
    (dst / "v1.0-mini" / "calibrated_sensor.json").write_text(json.dumps(list(cs.values())))
    return dst


def png_copy(src: Path, dst: Path) -> tuple[Path, dict]:
    """``src`` with every camera image as PNG (the decoded JPEG's pixels, lossless); {token: those pixels}."""
    sds, _, _ = _copy(src, dst)
    pixels = {}
    for sd in sds:
        if sd["fileformat"] != "jpg":
            continue
        p = dst / sd["filename"]
        img = cv2.imread(str(p))
        p.unlink()
        sd["filename"], sd["fileformat"] = sd["filename"][:-4] + ".png", "png"
        cv2.imwrite(str(dst / sd["filename"]), img)
        pixels[sd["token"]] = img
    (dst / "v1.0-mini" / "sample_data.json").write_text(json.dumps(sds))
    return dst, pixels


def _prep(root: Path, out: Path) -> tuple[float, int]:
    shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    run_prep(PrepOptions(dataroot=str(root), out=str(out)))
    return time.perf_counter() - t, sum(f.stat().st_size for f in out.glob("shard-*.arrow"))


def _rate(shards: Path, min_size) -> float:
    ds = AdjacentFrameDataset(str(shards), shuffle=False, verify="none", decode_min_size=min_size)
    t = time.perf_counter()
    n = sum(1 for _ in ds)
    return n / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    src = Path(a.dataroot)
    tmp = Path(tempfile.mkdtemp(prefix="bench-rigs-"))
    mixed = mixed_copy(src, tmp / "mixed")
    png, pixels = png_copy(src, tmp / "png")
    jpg_t, jpg_b = _prep(src, tmp / "s_six")
    _prep(mixed, tmp / "s_mixed")
    png_t, png_b = _prep(png, tmp / "s_png")
    loader = {k: [] for k in ("six full", "mixed full", "six 160x90", "mixed 160x90")}
    prep_t = {"jpeg": [jpg_t], "png": [png_t]}
    for r in range(a.rounds):
        order = ("six", "mixed") if r % 2 == 0 else ("mixed", "six")
        for size, tag in ((None, "full"), ((160, 90), "160x90")):
            for arm in order:
                loader[f"{arm} {tag}"].append(_rate(tmp / f"s_{arm}", size))
        for fmt in (("jpeg", "png") if r % 2 else ("png", "jpeg")):
            prep_t[fmt].append(_prep(src if fmt == "jpeg" else png, tmp / ("s_six" if fmt == "jpeg" else "s_png"))[0])
    med = {k: float(np.median(v)) for k, v in {**loader, **prep_t}.items()}
    ds = AdjacentFrameDataset(str(tmp / "s_png"), shuffle=False, verify="none")
    diffs = []
    m = ds.src.meta
    for r in range(len(m.token)):
        got = cv2.imdecode(np.frombuffer(ds.src.jpeg(int(m.shard[r]), int(m.row[r])), np.uint8), cv2.IMREAD_COLOR)
        diffs.append(np.abs(got.astype(np.float64) - pixels[str(m.token[r])]).mean())
    n_img = len(m.token)
    print(f"machine: {machine()}\nworld: {src} ({n_img} camera images, 320x180), median of {a.rounds} rounds\n")
    print("| loader (current + 2 adjacent frames) | six cameras, one size | three at 240x240 | mixed / six |")
    print("|---|---|---|---|")
    for tag in ("full", "160x90"):
        six, mix = med[f"six {tag}"], med[f"mixed {tag}"]
        what = "every pixel decoded" if tag == "full" else "decode_min_size 160x90"
        print(f"| {what} | {six:.1f} samples/s | {mix:.1f} samples/s | {mix / six:.2f}x |")
    print("\n| prep of the same images | JPEG sources | PNG sources | PNG / JPEG |\n|---|---|---|---|")
    print(f"| prep seconds | {med['jpeg']:.2f} | {med['png']:.2f} | {med['png'] / med['jpeg']:.2f}x |")
    print(f"| shard bytes (cams + keyframes tables) | {jpg_b / 2**20:.2f} MB | {png_b / 2**20:.2f} MB | "
          f"{png_b / jpg_b:.2f}x |")
    print(f"\nstored JPEG (quality 95) vs the PNG's pixels: mean absolute difference {np.mean(diffs):.2f} grey levels "
          f"(max over images {np.max(diffs):.2f})")
    shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
