"""The built wheel works outside the checkout: it is built from the tree, installed into a fresh virtual environment
in a temporary folder (its dependencies are this environment's packages, reached through a path file, so nothing is
downloaded; the checkout's own editable install is not among them), and from a folder outside the repository it
prints its version and help, writes a tiny synthetic world, prepares it and pre-trains for two steps. The package
data (the compiled rasterizer's C++ sources) is inside the wheel."""

from __future__ import annotations

import os
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

import visionpad

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _run(cmd, cwd, env, timeout=600):
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, (cmd, p.stdout[-2000:], p.stderr[-3000:])
    return p.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp / "dist"),
          str(REPO)], tmp, os.environ)
    wheels = list((tmp / "dist").glob("visionpad-*.whl"))
    assert len(wheels) == 1, wheels
    _run([sys.executable, "-m", "venv", str(tmp / "venv")], tmp, os.environ)
    py = tmp / "venv" / "bin" / "python"
    _run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheels[0])], tmp, os.environ)
    # the dependencies: this environment's site-packages as a plain path (a path line in a .pth file does not run the
    # .pth files inside it, so the checkout's editable visionpad stays out)
    fresh_site = Path(subprocess.check_output([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                              text=True).strip())
    ours = {sysconfig.get_paths()["purelib"], *site.getsitepackages()}
    (fresh_site / "zz_dependencies.pth").write_text("\n".join(sorted(ours)) + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{tmp / 'venv' / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    work = tmp / "elsewhere"
    work.mkdir()
    return tmp / "venv" / "bin", work, env, fresh_site


def test_the_wheel_installs_and_runs_outside_the_checkout(installed):
    bin_, work, env, fresh_site = installed
    where = _run([str(bin_ / "python"), "-c", "import visionpad, visionpad.prep, visionpad.train, visionpad.datasets;"
                  "print(visionpad.__file__)"], work, env)
    assert Path(where.strip()).is_relative_to(fresh_site), where          # the wheel's copy, not the checkout's
    assert (fresh_site / "visionpad" / "render" / "csrc" / "project.cpp").is_file()
    assert _run([str(bin_ / "visionpad"), "--version"], work, env).strip().endswith(visionpad.__version__)
    assert "pretrain" in _run([str(bin_ / "visionpad"), "--help"], work, env)
    _run([str(bin_ / "visionpad"), "synth", "--out", "world", "--scenes", "2", "--seconds", "1.5", "--width", "64",
          "--height", "36", "--no-occ3d", "--supersample", "1"], work, env)
    _run([str(bin_ / "visionpad"), "prep", "--dataroot", "world", "--out", "shards"], work, env)
    _run([str(bin_ / "visionpad"), "pretrain", "--shards", "shards", "--out", "pt", "--max-steps", "2",
          "--threads", "1", "input_size=(64,36)", "render_size=(48,27)", "grid_dims=(24,24,4)", "voxel_channels=8",
          "feat_channels=8", "vel_hidden=8", "gs_hidden=16", "warmup_steps=1", "log_every=1", "ckpt_every=100",
          "preview_every=0", "eval_every=0", "raster_backend=torch", "train_split=all"], work, env)
    assert (work / "pt" / "checkpoints" / "last.pt").is_file()
    assert not any(p.is_relative_to(REPO) for p in (work / "pt").rglob("*"))
