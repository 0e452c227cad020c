"""Loader throughput of two training streams against one shard folder of the same bytes (results:
benchmarks/results/data.md, "Two streams against one folder").

Two synthetic v1.0-trainval worlds of one rig with disjoint scene names (placeholder tables whose camera files have
nuScenes' bytes, ``synth --placeholder-images real``) are prepared three ways: each into its own
folder (the two streams) and both into one folder (``prep --dataroot A --dataroot B``: the same JPEG bytes, one
index). One epoch of pre-training samples (every sweep an anchor, adjacent frames -1/+1, decoded at the cpu-tiny
input size) is read through ``StreamingLoader`` from the one folder and from the mixture of the two streams (each
at repeat 1: the same samples), in alternating rounds on warm page cache; the ratio is mixture / one folder.

  python -m benchmarks.streams --out /tmp/streams [--scenes 4] [--size 1600x900] [--rounds 3] [--workers 0]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from benchmarks.common import machine

from visionpad.datasets import AdjacentFrameDataset, StreamingLoader
from visionpad.datasets.mixture import MixtureDataset
from visionpad.datasets.streams import StreamSpec

INPUT = (160, 90)  # the cpu-tiny input size: what a pre-training step decodes


def _worlds(out: Path, scenes: int, size) -> tuple[Path, Path, Path]:
    from visionpad.prep import PrepOptions, run_prep
    from visionpad.synth import SynthOptions, generate

    w, h = size
    roots = []
    for k in range(2):  # disjoint devkit train names: scenes k*scenes .. of the generator, one world each
        root = out / f"world{k}"
        if not (root / "v1.0-trainval" / "scene.json").exists():
            # placeholder tables with real bytes: every camera file its own ~150 KB JPEG at 1600x900, as nuScenes'
            generate(SynthOptions(out=str(root), version="v1.0-trainval", scenes=scenes, seconds=4.0, width=w,
                                  height=h, seed=21, scene_offset=1 + k * scenes, workers=2, placeholder=True,
                                  placeholder_bytes="real"))
        roots.append(root)
    folders = [out / "stream0", out / "stream1", out / "both"]
    for f, sources in zip(folders, ([roots[0]], [roots[1]], roots)):
        if not (f / "index.json").exists():
            run_prep(PrepOptions(dataroot=str(sources[0]), dataroots=tuple(str(r) for r in sources[1:]),
                                 version="v1.0-trainval", out=str(f), workers=2))
    return tuple(folders)


def _dataset(folder: Path) -> AdjacentFrameDataset:
    return AdjacentFrameDataset(str(folder), split=None, anchor="sweeps", offsets=(-1, 1), seed=0, shuffle=True,
                                batch_size=2, decode_min_size=INPUT)


def _epoch(ds, workers: int) -> tuple[int, float]:
    t0, n = time.perf_counter(), 0
    for b in StreamingLoader(ds, num_workers=workers):
        n += len(b["token"])
    return n, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--scenes", type=int, default=4, help="scenes per world")
    ap.add_argument("--size", default="1600x900", help="camera image size WxH (nuScenes': 1600x900)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=0)
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    s0, s1, both = _worlds(out, a.scenes, tuple(int(x) for x in a.size.split("x")))
    size_mb = sum(f.stat().st_size for f in both.rglob("*.arrow")) / 1e6
    rates = {"one folder": [], "two streams": []}
    n_samples = {}
    for r in range(a.rounds):
        for name in (("one folder", "two streams") if r % 2 == 0 else ("two streams", "one folder")):
            if name == "one folder":
                ds = _dataset(both)
            else:
                ds = MixtureDataset([_dataset(s0), _dataset(s1)], [StreamSpec(str(s0)), StreamSpec(str(s1))])
            n, dt = _epoch(ds, a.workers)
            n_samples[name] = n
            rates[name].append(n / dt)
            print(f"round {r + 1} {name}: {n} samples in {dt:.2f} s ({n / dt:.1f} samples/s)", flush=True)
    med = {k: statistics.median(v) for k, v in rates.items()}
    res = {"machine": machine(), "date": time.strftime("%Y-%m-%d"), "scenes_per_world": a.scenes, "size": a.size,
           "shards_mb": round(size_mb, 1), "workers": a.workers, "samples": n_samples, "samples_per_s": rates,
           "median": med, "ratio_streams_over_folder": med["two streams"] / med["one folder"]}
    print(json.dumps(res, indent=1))
    (out / "result.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
