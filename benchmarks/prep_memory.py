"""Prep's driver memory against the devkit's own load, at 1 / 10 / 100 % of nuScenes-trainval's structure.

The placeholder world of ``benchmarks.scale`` (850 scenes x 20 s at the real rates, every blob a hard link to one tiny
file) is written at each fraction (or reused); then, each in a fresh process and one after another:

* the devkit alone: ``NuScenes("v1.0-trainval", ...)`` (seconds, peak RSS): the floor any prep that reads the tables
  through the devkit has;
* prep's driver: ``run_prep`` with ``--workers`` pool processes (seconds, the driver's own peak RSS, the largest
  worker's peak RSS), and, with ``--baseline PYTHONPATH``, the same prep by another version of the package (a
  checkout's ``visionpad`` folder with ``prep``/``datasets``/``train`` linked in) side by side.

    python -m benchmarks.prep_memory --work runs/scale [--fractions 0.01,0.1,1.0] [--baseline /tmp/oldpkg]

Prints a markdown table: driver peak above the devkit's, and its growth between sizes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from benchmarks.scale import DEVKIT, SCENE_SECONDS, TRAINVAL_SCENES, _run_json, fraction_parser

PY = sys.executable

PREP = """
import json, resource, time, logging
from visionpad.prep import PrepOptions, run_prep
t = time.perf_counter()
s = run_prep(PrepOptions(dataroot={root!r}, version="v1.0-trainval", out={out!r}, workers={workers}))
print(json.dumps({{"prep_s": time.perf_counter() - t, "shards": s["shards"], "images": s["images"],
                  "driver_peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "worker_peak_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}}))
"""


def world(work: Path, fraction: float, workers: int) -> Path:
    scenes = max(2, int(round(TRAINVAL_SCENES * fraction)))
    root = work / f"world-{scenes}"
    if not (root / "v1.0-trainval" / "sample_data.json").exists():
        subprocess.run([PY, "-m", "visionpad", "synth", "--out", str(root), "--version", "v1.0-trainval", "--scenes",
                        str(scenes), "--seconds", str(SCENE_SECONDS), "--width", "32", "--height", "18",
                        "--placeholder-images", "--workers", str(workers)], check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
    return root


def prep(root: Path, out: Path, workers: int, pythonpath: str | None) -> dict:
    subprocess.run(["rm", "-rf", str(out)], check=True)
    env = {"VISIONPAD_CACHE": str(out) + "-cache"}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    # run from / so that the checkout this benchmark lives in is not first on sys.path
    code = "import os; os.chdir('/')\n" + PREP.format(root=str(root), out=str(out), workers=workers)
    res = _run_json(code, env)
    subprocess.run(["rm", "-rf", str(out), str(out) + "-cache"], check=True)
    return res


def measure(work: Path, fraction: float, workers: int, baseline: str | None) -> dict:
    root = world(work, fraction, workers)
    res = {"fraction": fraction, "scenes": int(root.name.split("-")[1]), "devkit": _run_json(DEVKIT.format(root=str(root)))}
    res["prep"] = prep(root, work / "prep-out", workers, None)
    if baseline:
        res["baseline"] = prep(root, work / "prep-out", workers, baseline)
    return res


def table(results: list[dict]) -> str:
    base = any("baseline" in r for r in results)
    h = ("| fraction | scenes | images | devkit load s / peak MB | prep s | driver peak MB | above the devkit MB | "
         "largest worker MB | shards |")
    if base:
        h += " baseline prep s | baseline driver peak MB | baseline above the devkit MB | prep s ratio | shards (baseline) |"
    lines = [h, "|" + "---|" * (h.count("|") - 1)]
    for r in results:
        d, p = r["devkit"], r["prep"]
        line = (f"| {r['fraction']:g} | {r['scenes']} | {p['images']} | {d['load_s']:.1f} / {d['peak_mb']:.0f} | "
                f"{p['prep_s']:.1f} | {p['driver_peak_mb']:.0f} | {p['driver_peak_mb'] - d['peak_mb']:.0f} | "
                f"{p['worker_peak_mb']:.0f} | {p['shards']} |")
        if base and "baseline" in r:
            b = r["baseline"]
            line += (f" {b['prep_s']:.1f} | {b['driver_peak_mb']:.0f} | {b['driver_peak_mb'] - d['peak_mb']:.0f} | "
                     f"{p['prep_s'] / b['prep_s']:.2f} | {b['shards']} |")
        lines.append(line)
    return "\n".join(lines)


def main(argv=None):
    ap = fraction_parser(__doc__)
    ap.add_argument("--baseline", default=None, help="PYTHONPATH of another version of the package, run side by side")
    a = ap.parse_args(argv)
    work = Path(a.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    results = []
    for f in (float(x) for x in a.fractions.split(",")):
        r = measure(work, f, a.workers, a.baseline)
        print(json.dumps(r), flush=True)
        results.append(r)
        (work / "prep_memory.json").write_text(json.dumps(results, indent=1))
    print(table(results))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    main()
