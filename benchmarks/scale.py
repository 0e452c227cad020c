"""Cost as the data grows: prep, index.json and dataset start-up at 1 / 10 / 100 % of nuScenes-trainval's structure.

A placeholder world (``visionpad synth --placeholder-images``: 850 scenes x 20 s at the real rates, 6 cameras at
12 Hz, LIDAR_TOP at 20 Hz, every blob a hard link to one tiny file) is written at each fraction; what is measured
is metadata scale, not pixels:

* the devkit's own load of the tables (``NuScenes(...)``: seconds, peak RSS), prep (seconds, peak RSS of the
  driver and of its workers), ``index.json`` bytes, shard bytes;
* dataset start-up of one rank (``AdjacentFrameDataset(split="train")``: index read, file checks, metadata,
  subset, chain walk), cold (a fresh cache: files hashed, metadata built and written) and warm (metadata
  memory-mapped), each in a fresh process, with its peak RSS and the build-in-every-process baseline
  (``datasets.meta.build``, what each process did before the shared metadata) timed in the same process;
* two ranks started together on a fresh cache: each one's start-up time, and how many built the metadata;
* two loader workers of a warm rank after touching every metadata array: RSS, PSS and private dirty bytes (what
  a worker copied or wrote) per worker.

    python -m benchmarks.scale --work runs/scale [--fractions 0.01,0.1,1.0]

Prints a markdown table and the fitted growth (exponent of time or bytes against images, log-log least squares).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

TRAINVAL_SCENES = 850
SCENE_SECONDS = 20.0
PY = sys.executable


def _run_json(code: str, env=None) -> dict:
    """Run ``code`` in a fresh interpreter; it prints one JSON line last."""
    out = subprocess.run([PY, "-c", code], capture_output=True, text=True, env={**os.environ, **(env or {})})
    if out.returncode:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def _timed(cmd: list[str], env=None) -> tuple[float, float]:
    """(seconds, peak RSS MB of the command's largest process) of a command run to completion."""
    t = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, **(env or {})})
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return time.perf_counter() - t, max(peak, before) / 1024


DEVKIT = """
import json, resource, time
t = time.perf_counter()
from nuscenes.nuscenes import NuScenes
t1 = time.perf_counter()
NuScenes("v1.0-trainval", {root!r}, verbose=False)
print(json.dumps({{"import_s": t1 - t, "load_s": time.perf_counter() - t1,
                  "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""

STARTUP = """
import json, resource, time
t0 = time.perf_counter()
from visionpad.datasets.adjacent import AdjacentFrameDataset
from visionpad.datasets import meta as M
from visionpad.shards.splits import resolve_split
import visionpad.datasets.source as S
t1 = time.perf_counter()
resolve_split("train", "", "v1.0-trainval")  # the devkit's split lists: imported once, timed apart
t2 = time.perf_counter()
ds = AdjacentFrameDataset({shards!r}, split="train", world_size={world}, rank={rank})
t3 = time.perf_counter()
out = {{"import_s": t1 - t0, "splits_import_s": t2 - t1, "startup_s": t3 - t2, "built": ds.src.built_meta,
        "samples": ds.num_samples, "rows": len(ds.src.meta), "per_rank": len(ds),
        "meta_mb": sum(getattr(ds.src.meta, a).nbytes for a in M.ARRAYS) / 2**20,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}
if {baseline}:
    tb = time.perf_counter()
    src = ds.src
    M.build([src.reader(i)[0].read_all() for i in range(len(src.shards))])
    src.drop_handles()
    out["build_in_process_s"] = time.perf_counter() - tb
    out["peak_after_build_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(out))
"""

WORKERS = """
import json, numpy as np, torch
from torch.utils.data import DataLoader, IterableDataset
from visionpad.datasets.adjacent import AdjacentFrameDataset
from visionpad.datasets import meta as M

def smaps():
    vals = {{}}
    for line in open("/proc/self/smaps_rollup"):
        k, *v = line.split()
        if v and v[-1] == "kB":
            vals[k.rstrip(":")] = int(v[0]) / 1024
    return vals

class Touch(IterableDataset):
    def __init__(self, ds):
        self.ds = ds
    def __iter__(self):
        m = self.ds.src.meta
        for a in M.ARRAYS:  # every page of every metadata array
            x = getattr(m, a)
            x.reshape(len(x), -1).view(np.uint8).sum()  # a view of the mapped pages: no copy
        it = iter(self.ds)
        for _ in range(4):
            next(it)
        s = smaps()
        # Private_Dirty: memory this worker wrote or copied (a copy of the metadata would land here);
        # Private_Clean: file pages no other process had mapped yet at this moment (shareable page cache)
        yield {{"rss": s["Rss"], "pss": s["Pss"], "private_dirty": s["Private_Dirty"],
               "private_clean": s["Private_Clean"], "shared": s["Shared_Clean"] + s["Shared_Dirty"]}}

ds = AdjacentFrameDataset({shards!r}, split="train")
dl = DataLoader(Touch(ds), batch_size=None, num_workers=2)
rows = list(dl)
main = smaps()
print(json.dumps({{"workers": rows, "rank": {{"rss": main["Rss"], "pss": main["Pss"]}}}}))
"""


def measure(work: Path, fraction: float, workers: int) -> dict:
    scenes = max(2, int(round(TRAINVAL_SCENES * fraction)))
    root, shards = work / f"world-{scenes}", work / f"shards-{scenes}"
    res = {"fraction": fraction, "scenes": scenes}
    if not (root / "v1.0-trainval" / "sample_data.json").exists():
        res["synth_s"], _ = _timed([PY, "-m", "visionpad", "synth", "--out", str(root), "--version", "v1.0-trainval",
                                    "--scenes", str(scenes), "--seconds", str(SCENE_SECONDS), "--width", "32",
                                    "--height", "18", "--placeholder-images", "--workers", str(workers)])
    res["tables_mb"] = sum(p.stat().st_size for p in (root / "v1.0-trainval").glob("*.json")) / 2**20
    res["devkit"] = _run_json(DEVKIT.format(root=str(root)))
    cache = work / f"cache-{scenes}"
    env = {"VISIONPAD_CACHE": str(cache)}
    subprocess.run(["rm", "-rf", str(shards), str(cache)], check=True)
    res["prep_s"], res["prep_peak_mb"] = _timed([PY, "-m", "visionpad", "prep", "--dataroot", str(root), "--version",
                                                 "v1.0-trainval", "--out", str(shards), "--workers", str(workers)], env)
    idx = json.loads((shards / "index.json").read_text())
    res["images"], res["keyframes"] = idx["num_images"], idx["num_keyframes"]
    res["index_bytes"] = (shards / "index.json").stat().st_size
    res["shards"] = len(idx["shards"])
    res["shard_mb"] = sum(f["bytes"] for s in idx["shards"] for f in s["files"].values()) / 2**20
    subprocess.run(["rm", "-rf", str(cache)], check=True)
    res["cold"] = _run_json(STARTUP.format(shards=str(shards), world=1, rank=0, baseline=False), env)
    res["warm"] = _run_json(STARTUP.format(shards=str(shards), world=1, rank=0, baseline=True), env)
    # two ranks at once on a fresh cache
    subprocess.run(["rm", "-rf", str(cache)], check=True)
    procs = [subprocess.Popen([PY, "-c", STARTUP.format(shards=str(shards), world=2, rank=r, baseline=False)],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                              env={**os.environ, **env}) for r in range(2)]
    res["ranks"] = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    res["workers"] = _run_json(WORKERS.format(shards=str(shards)), env)
    return res


def fit(x, y) -> float:
    """Exponent b of y ~ a x^b (log-log least squares)."""
    return float(np.polyfit(np.log(x), np.log(y), 1)[0]) if len(x) > 1 else float("nan")


def table(results: list[dict]) -> str:
    h = ("| fraction | scenes | images | tables MB | devkit load s / peak MB | prep s / peak MB | index.json bytes | "
         "shards (MB) | start-up cold s | start-up warm s (build-per-process s) | warm peak MB | metadata MB | "
         "2 ranks at once s (built) | per worker: private dirty / PSS MB |")
    lines = [h, "|" + "---|" * (h.count("|") - 1)]
    for r in results:
        w = r["workers"]["workers"]
        ranks = " / ".join(f"{k['startup_s']:.2f}" for k in r["ranks"])
        built = sum(k["built"] for k in r["ranks"])
        mem = " / ".join(f"{x['private_dirty']:.0f} / {x['pss']:.0f}" for x in w)
        lines.append(
            f"| {r['fraction']:g} | {r['scenes']} | {r['images']} | {r['tables_mb']:.0f} | "
            f"{r['devkit']['load_s']:.1f} / {r['devkit']['peak_mb']:.0f} | {r['prep_s']:.1f} / {r['prep_peak_mb']:.0f} | "
            f"{r['index_bytes']} | {r['shards']} ({r['shard_mb']:.0f}) | {r['cold']['startup_s']:.2f} | "
            f"{r['warm']['startup_s']:.2f} ({r['warm']['build_in_process_s']:.2f}) | {r['warm']['peak_mb']:.0f} | "
            f"{r['warm']['meta_mb']:.0f} | "
            f"{ranks} ({built}) | {mem} |")
    n = [r["images"] for r in results]
    growth = {
        "devkit load s": fit(n, [r["devkit"]["load_s"] for r in results]),
        "prep s": fit(n, [r["prep_s"] for r in results]),
        "index.json bytes": fit(n, [r["index_bytes"] for r in results]),
        "start-up warm s": fit(n, [r["warm"]["startup_s"] for r in results]),
        "start-up cold s": fit(n, [r["cold"]["startup_s"] for r in results]),
        "metadata MB": fit(n, [r["warm"]["meta_mb"] for r in results]),
    }
    lines.append("")
    lines.append("fitted growth (exponent against images): " + ", ".join(f"{k} {v:.2f}" for k, v in growth.items()))
    return "\n".join(lines)


def fraction_parser(doc: str) -> argparse.ArgumentParser:
    """The options of a benchmark over fractions of trainval's structure: --work, --fractions, --workers."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--work", default="runs/scale", help="where the placeholder worlds are written (and reused)")
    ap.add_argument("--fractions", default="0.01,0.1,1.0")
    ap.add_argument("--workers", type=int, default=2)
    return ap


def main(argv=None):
    ap = fraction_parser(__doc__)
    ap.add_argument("--workers-only", action="store_true",
                    help="measure the loader workers' memory again on the shards of an earlier run (results.json)")
    a = ap.parse_args(argv)
    work = Path(a.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    if a.workers_only:
        results = json.loads((work / "results.json").read_text())
        for r in results:
            env = {"VISIONPAD_CACHE": str(work / f"cache-{r['scenes']}")}
            r["workers"] = _run_json(WORKERS.format(shards=str(work / f"shards-{r['scenes']}")), env)
        (work / "results.json").write_text(json.dumps(results, indent=1))
        print(table(results))
        return
    results = []
    for f in (float(x) for x in a.fractions.split(",")):
        r = measure(work, f, a.workers)
        print(json.dumps(r), flush=True)
        results.append(r)
        (work / "results.json").write_text(json.dumps(results, indent=1))
    print(table(results))


if __name__ == "__main__":
    main()
