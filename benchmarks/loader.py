"""Loader throughput on the same shards (results: benchmarks/results/data.md).

  ours       AdjacentFrameDataset (memory-mapped shards, zero-copy JPEG views, cv2 decode)
  per-file   what mmdet3d-style pipelines do: devkit look-ups + cv2.imread per image
  decode     the decode-only limit: cv2.imdecode of the same JPEG bytes already in memory
  reduced    ours with ``decode_min_size`` (--min-size, default the cpu-tiny input 160x90): JPEGs decoded at 1/2-1/8
             in the DCT domain; against ours decoding every pixel and resizing to the same size (cv2 INTER_AREA)
  inputs     --inputs 800x450,160x90 (1600x900 shards; the light and cpu-tiny input sizes): samples with 3 input
             frames (current + --history) and 2 adjacent frames, reduced decode vs every pixel decoded, and vs the
             decode-only limit of the same reduced decode (cv2.imdecode at that reduction, bytes in memory)
  python -m benchmarks.loader --dataroot D --shards S [--min-size 160x90]
  python -m benchmarks.loader --dataroot D --shards S --inputs 800x450,160x90 [--history 1,2]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.common import machine

from visionpad.datasets import AdjacentFrameDataset
from visionpad.geometry.poses import invert_rigid_np, pose_matrix_np


def per_file(nusc, root, sample_tokens_by_view, offsets=(-1, 1)):
    """What mmdet3d/UniPAD-style pipelines do per sample: NuScenes.get_sample_data for every image (path,
    boxes, K, as UniPAD's converter and loaders call it), record look-ups for the poses, cv2.imread."""
    for toks in sample_tokens_by_view:
        out = []
        for tok in toks:
            sd = nusc.get("sample_data", tok)
            frames = [sd]
            for o in offsets:
                w = sd
                for _ in range(abs(o)):
                    w = nusc.get("sample_data", w["next"] if o > 0 else w["prev"])
                frames.append(w)
            Ts = []
            for f in frames:
                path, _, _ = nusc.get_sample_data(f["token"])
                img = cv2.imread(path, cv2.IMREAD_COLOR)[:, :, ::-1]
                cs = nusc.get("calibrated_sensor", f["calibrated_sensor_token"])
                ep = nusc.get("ego_pose", f["ego_pose_token"])
                Ts.append(pose_matrix_np(ep["translation"], ep["rotation"]) @ pose_matrix_np(cs["translation"], cs["rotation"]))
                out.append(img.astype(np.float32) / 255)
            for Ta in Ts[1:]:
                invert_rigid_np(Ta) @ Ts[0]
        yield out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--shards", required=True)
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--min-size", default="160x90", help="WxH the model reads (the reduced-decode comparison)")
    ap.add_argument("--inputs", default=None, help="WxH,WxH: only the multi-frame reduced-decode table at these sizes")
    ap.add_argument("--history", default="1,2", help="--inputs: camera sweeps back of the historical input frames")
    a = ap.parse_args()
    if a.inputs:
        return inputs_table(a)
    min_size = tuple(int(x) for x in a.min_size.lower().split("x"))
    ds = AdjacentFrameDataset(a.shards, shuffle=False, verify="none")
    n = ds.num_samples
    for _ in ds:  # warm the page cache of the shard files (the baselines read warm files too)
        pass
    t = time.perf_counter()
    toks, size = [], None
    for s in ds:  # keep only what the baselines need: holding every decoded sample would measure page faults
        toks.append(s["token"])
        size = tuple(s["images"].shape[-2:])
    ours = n / (time.perf_counter() - t)
    from nuscenes.nuscenes import NuScenes

    with contextlib.redirect_stdout(io.StringIO()):
        nusc = NuScenes(a.version, a.dataroot, verbose=False)
    t = time.perf_counter()
    for _ in per_file(nusc, Path(a.dataroot), toks):
        pass
    base = n / (time.perf_counter() - t)
    blobs = []
    for i in range(n):
        rows = np.concatenate([ds.cur_rows[i], ds.adj_rows[i].reshape(-1)])
        blobs.append([bytes(ds.src.jpeg(int(ds.src.meta.shard[r]), int(ds.src.meta.row[r]))) for r in rows])
    bufs = [[np.frombuffer(b, np.uint8) for b in bl] for bl in blobs]
    t = time.perf_counter()
    for bl in bufs:
        for b in bl:
            cv2.imdecode(b, cv2.IMREAD_COLOR)[:, :, ::-1].astype(np.float32) / 255
    dec = n / (time.perf_counter() - t)
    # the model reads min_size: every pixel decoded then resized, vs decoded reduced (then resized the rest)
    t = time.perf_counter()
    for s in ds:
        for img in s["images"]:
            cv2.resize(img.permute(1, 2, 0).numpy(), min_size, interpolation=cv2.INTER_AREA)
    full_resized = n / (time.perf_counter() - t)
    red = AdjacentFrameDataset(a.shards, shuffle=False, verify="none", decode_min_size=min_size)
    t = time.perf_counter()
    for s in red:
        red_size = tuple(s["images"].shape[-2:])
        for img in s["images"]:
            cv2.resize(img.permute(1, 2, 0).numpy(), min_size, interpolation=cv2.INTER_AREA)
    reduced = n / (time.perf_counter() - t)
    print(f"machine: {machine()}")
    print(f"{n} samples x {len(ds.channels)} cameras x {1 + len(ds.offsets)} frames, images {size[1]}x{size[0]}, 1 process\n")
    print("| loader | samples/s | ours / it |")
    print("|---|---|---|")
    print(f"| ours (AdjacentFrameDataset) | {ours:.1f} | 1.00 |")
    print(f"| per-file baseline (devkit get_sample_data + cv2.imread) | {base:.1f} | {ours / base:.2f}x |")
    print(f"| decode-only limit (cv2.imdecode + float, bytes in memory) | {dec:.1f} | {ours / dec:.2f}x |")
    print(f"\nThe model reads {min_size[0]}x{min_size[1]} (current frames only, resized with INTER_AREA):\n")
    print("| loader | samples/s | reduced / it |")
    print("|---|---|---|")
    print(f"| reduced decode (decode_min_size, images {red_size[1]}x{red_size[0]}) + resize | {reduced:.1f} | 1.00 |")
    print(f"| every pixel decoded + resize | {full_resized:.1f} | {reduced / full_resized:.2f}x |")


def _rate(ds) -> float:
    t = time.perf_counter()
    n = sum(1 for _ in ds)
    return n / (time.perf_counter() - t)


def inputs_table(a):
    from visionpad.datasets.frames import REDUCED_DECODE_FLAG, reduction

    history = tuple(int(h) for h in a.history.split(","))
    kw = dict(shuffle=False, verify="none", offsets=(-1, 1), history=history)
    full = AdjacentFrameDataset(a.shards, **kw)
    for _ in full:  # warm the page cache
        pass
    rows = []
    for size in a.inputs.split(","):
        W, H = (int(x) for x in size.lower().split("x"))
        red = AdjacentFrameDataset(a.shards, decode_min_size=(W, H), **kw)
        # the decode-only limit of the same reduced decode: the same JPEGs, already in memory
        blobs = []
        for i in range(red.num_samples):
            rs = np.concatenate([red.cur_rows[i], red.adj_rows[i].reshape(-1), red.hist_rows[i].reshape(-1)])
            blobs.append([(np.frombuffer(bytes(red.src.jpeg(int(red.src.meta.shard[r]), int(red.src.meta.row[r]))),
                                         np.uint8), REDUCED_DECODE_FLAG[reduction(int(red.src.meta.width[r]),
                                                                        int(red.src.meta.height[r]), (W, H))])
                           for r in rs])
        r_full, r_red = _rate(full), _rate(red)
        t = time.perf_counter()
        for bl in blobs:
            for b, flag in bl:
                cv2.imdecode(b, flag)[:, :, ::-1].astype(np.float32) / 255
        r_dec = len(blobs) / (time.perf_counter() - t)
        s = next(iter(red))
        rows.append((f"{W}x{H}", f"{s['images'].shape[-1]}x{s['images'].shape[-2]}", r_red, r_full, r_dec))
    s = next(iter(full))
    print(f"machine: {machine()}")
    print(f"{full.num_samples} samples x {len(full.channels)} cameras x (1 current + {len(history)} historical + 2 "
          f"adjacent) frames, stored {s['images'].shape[-1]}x{s['images'].shape[-2]}, 1 process\n")
    print("| model input | decoded at | reduced samples/s | every pixel samples/s | decode-only limit samples/s "
          "| reduced / every pixel | reduced / limit |")
    print("|---|---|---|---|---|---|---|")
    for size, dec_at, r_red, r_full, r_dec in rows:
        print(f"| {size} | {dec_at} | {r_red:.2f} | {r_full:.2f} | {r_dec:.2f} | {r_red / r_full:.2f}x | "
              f"{r_red / r_dec:.2f}x |")


if __name__ == "__main__":
    main()
