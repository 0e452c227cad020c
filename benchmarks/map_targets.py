"""Map ground truth per sample (results: benchmarks/results/map.md), side by side on the same key frames:

  ours     the key frame's stored vectors (shard table) -> moved into the reference frame -> the 8 model channels and
           UniAD's filtered thing masks on the 200 x 200 BEVFusion canvas (``datasets.fields.MapLayers``)
  devkit   what BEVFusion's ``LoadBEVSegmentation`` does per sample: ``NuScenesMap.get_map_mask`` of its six classes'
           layers (divider = road_divider + lane_divider) on the same canvas, around the same pose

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
from visionpad.map.targets import channel_masks, uniad_thing_masks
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
    t0 = time.perf_counter()
    for r in rows:
        els = transform_elements(map_elements(r["map_elements"]), np.eye(4))
        uniad_thing_masks(els, canvas, channel_masks(els, canvas))
    ours = (time.perf_counter() - t0) / len(rows)
    t0 = time.perf_counter()
    for r in rows:
        T = np.asarray(r["map_T_global_ref"]).reshape(4, 4)
        yaw = np.degrees(np.arctan2(T[1, 0], T[0, 0]))
        maps[r["map_location"]].get_map_mask((T[0, 3], T[1, 3], 100.0, 100.0), yaw, BEVFUSION_LAYERS, (200, 200))
    devkit = (time.perf_counter() - t0) / len(rows)
    print(f"machine: {machine()}; {len(rows)} key frames of {a.shards}, canvas 200 x 200 at 0.5 m")
    print("| ground truth per sample | ms | ratio |")
    print("|---|---|---|")
    print(f"| devkit get_map_mask, BEVFusion's 6 classes (7 layers) | {devkit * 1e3:.1f} | 1.00 |")
    print(f"| ours: stored vectors -> 8 channels + UniAD's 3 filtered thing masks | {ours * 1e3:.1f} | "
          f"{ours / devkit:.2f} |")


if __name__ == "__main__":
    main()
