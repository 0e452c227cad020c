"""Prep's driver memory is the devkit's tables plus a bound that does not grow with the images: measured with
``resource`` (peak RSS) in a fresh process per world, on placeholder worlds of 4 and 32 scenes (8x the images)."""

import json
import os
import subprocess
import sys

import pytest

from visionpad.synth import generate
from visionpad.synth.writer import SynthOptions

MEASURE = """
import json, resource, sys
import visionpad.prep.run as R
from visionpad.prep import PrepOptions
from visionpad.prep.scan import load_nuscenes
import visionpad.prep.shard_writer  # its imports (pyarrow, cv2) before the first mark: they are not the data's
peak = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
root, out = sys.argv[1], sys.argv[2]
nusc = load_nuscenes(root, "v1.0-trainval")
after_devkit = peak()
R.load_nuscenes = lambda *a: nusc  # the devkit's tables, loaded once and measured apart
s = R.run_prep(PrepOptions(dataroot=root, version="v1.0-trainval", out=out, workers=2, shard_max_images=1000))
print(json.dumps({"after_devkit": after_devkit, "after_prep": peak(), "images": s["images"], "shards": s["shards"]}))
"""

# what the records of every image held at once would add: ~3.5 KB of Python objects an image (measured: 117k images
# of a placeholder world held 410 MB), so 20k more images ~70 MB; the driver's growth must stay far below that
GROWTH_LIMIT_MB = 20.0


def _measure(tmp_path, scenes: int) -> dict:
    root = tmp_path / f"world-{scenes}"
    # one process: a child forked from this one (which may already run torch's OpenMP threads) could not use them
    generate(SynthOptions(out=str(root), version="v1.0-trainval", scenes=scenes, seconds=10.0, width=32, height=18,
                          placeholder=True, workers=1))
    out = subprocess.run([sys.executable, "-c", MEASURE, str(root), str(tmp_path / f"shards-{scenes}")],
                         capture_output=True, text=True, env={**os.environ, "VISIONPAD_CACHE": str(tmp_path / "c")})
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_driver_memory_above_the_devkit_does_not_grow_with_the_images(tmp_path):
    small, large = _measure(tmp_path, 4), _measure(tmp_path, 32)
    assert large["images"] >= 7.5 * small["images"] and large["shards"] == 32  # one scene a shard (720+ images)
    above = lambda m: m["after_prep"] - m["after_devkit"]
    growth = above(large) - above(small)
    assert growth < GROWTH_LIMIT_MB, (small, large)
    # and the bound itself is small: the survey and a few queued shards (the pool writes them)
    assert above(large) < 60, large
