"""Map ground truth per sample (results: benchmarks/results/map.md), side by side on the same key frames:

  devkit      what BEVFusion's ``LoadBEVSegmentation`` does per sample: ``NuScenesMap.get_map_mask`` of its six
              classes' layers (divider = road_divider + lane_divider) on the same canvas, around the same pose
  published   the key frame's stored vectors (shard table) -> the 8 model channels and UniAD's filtered thing masks
              on the 200 x 200 BEVFusion canvas, the default rule (``datasets.fields.MapLayers``)
  centre-inside  the same with ``map_masks=centre-inside``

Beside the times, each rule's cells and IoU against the devkit's masks per BEVFusion class, over all the frames.

  python -m benchmarks.map_targets --dataroot D --shards S [--samples 48]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from benchmarks.common import machine

from visionpad.datasets.fields import map_elements
from visionpad.map.canvas import CANVASES
from visionpad.map.raster import transform_elements
from visionpad.map.classes import BEVFUSION_CLASSES, MAP_CLASSES
from visionpad.map.targets import sample_targets
from visionpad.shards.index import read_index

BEVFUSION_LAYERS = ["drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider",
                    "lane_divider"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--shards", required=True)
    ap.add_argument("--samples", type=int, default=48)
    a = ap.parse_args()
    from nuscenes.map_expansion.map_api import NuScenesMap

    idx = read_index(a.shards)
    rows = []
    for sh in idx.shards:
        t = pa.ipc.open_file(str(Path(a.shards) / sh.files["keyframes"].file)).read_all()
        rows += [r for r in t.select(["map_location", "map_T_global_ref", "map_elements"]).to_pylist() if r["map_location"]]
    rows = rows[:a.samples]
    canvas = CANVASES["bevfusion"]
    with contextlib.redirect_stdout(io.StringIO()):
        maps = {loc: NuScenesMap(a.dataroot, loc) for loc in {r["map_location"] for r in rows}}
    bev = [MAP_CLASSES.index(c) for c in BEVFUSION_CLASSES]
    times, masks = {}, {}
    for rule in ("published", "centre-inside"):
        t0, out = time.perf_counter(), []
        for r in rows:
            els = transform_elements(map_elements(r["map_elements"]), np.eye(4))
            out.append(sample_targets(els, canvas, rule)[0][bev])
        times[rule], masks[rule] = (time.perf_counter() - t0) / len(rows), np.stack(out).astype(bool)
    t0, out = time.perf_counter(), []
    for r in rows:
        T = np.asarray(r["map_T_global_ref"]).reshape(4, 4)
        yaw = np.degrees(np.arctan2(T[1, 0], T[0, 0]))
        out.append(maps[r["map_location"]].get_map_mask((T[0, 3], T[1, 3], 100.0, 100.0), yaw, BEVFUSION_LAYERS,
                                                        (200, 200)))
    devkit = (time.perf_counter() - t0) / len(rows)
    dk = np.stack([_bevfusion_classes(m) for m in out])
    print(f"machine: {machine()}; {len(rows)} key frames of {a.shards}, canvas 200 x 200 at 0.5 m")
    print("| ground truth per sample | ms | ratio |")
    print("|---|---|---|")
    print(f"| devkit get_map_mask, BEVFusion's 6 classes (7 layers) | {devkit * 1e3:.1f} | 1.00 |")
    for rule in times:
        print(f"| {rule}: stored vectors -> 8 channels + UniAD's 3 filtered thing masks | {times[rule] * 1e3:.1f} | "
              f"{times[rule] / devkit:.2f} |")
    print()
    print("| class | devkit cells | " + " | ".join(f"{r} cells | {r} IoU" for r in masks) + " |")
    print("|---|---|" + "---|---|" * len(masks))
    for k, c in enumerate(BEVFUSION_CLASSES):
        d = dk[:, k]
        cols = []
        for r, m in masks.items():
            u = (m[:, k] | d).sum()
            cols += [f"{int(m[:, k].sum()):,}", "absent" if u == 0 else f"{(m[:, k] & d).sum() / u:.3f}"]
        print(f"| {c} | {int(d.sum()):,} | " + " | ".join(cols) + " |")


def _bevfusion_classes(m: np.ndarray) -> np.ndarray:
    """bool [6, X, Y]: get_map_mask's [7, H, W] of BEVFUSION_LAYERS as LoadBEVSegmentation maps and transposes it."""
    m = m.transpose(0, 2, 1).astype(bool)
    out = [m[BEVFUSION_LAYERS.index(c)] for c in BEVFUSION_CLASSES if c != "divider"]
    return np.stack(out + [m[BEVFUSION_LAYERS.index("road_divider")] | m[BEVFUSION_LAYERS.index("lane_divider")]])


if __name__ == "__main__":
    main()
