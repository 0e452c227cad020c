"""Shared helpers for the benchmarks: the nuScenes camera rig, a voxel-anchored scene, peak memory."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from visionpad.config import Config
from visionpad.conventions import CAMERA_CHANNELS
from visionpad.geometry.camera import K_opencv_to_raster
from visionpad.geometry.poses import pose_matrix_np
from visionpad.geometry.voxels import voxel_centres
from visionpad.model.gaussian_decoder import activate
from visionpad.synth import rig


def machine() -> str:
    from visionpad.machine import machine_description

    return f"{machine_description()}, threads {torch.get_num_threads()}"


def rig_cameras(width: int, height: int, dtype=torch.float32):
    """viewmats [6,4,4] (ego = world at the origin) and rasterizer Ks [6,3,3] of the nuScenes rig."""
    views, Ks = [], []
    for ch in CAMERA_CHANNELS:
        _, _, _, t, q, _ = rig.CAMERAS[ch]
        views.append(np.linalg.inv(pose_matrix_np(t, q)))
        Ks.append(rig.intrinsics(ch, width, height))
    return (torch.tensor(np.stack(views), dtype=dtype),
            K_opencv_to_raster(torch.tensor(np.stack(Ks), dtype=dtype)))


def voxel_gaussians(dims=(64, 64, 5), lo=(-54.0, -54.0, -5.0), hi=(54.0, 54.0, 3.0), seed=0, C=16):
    """A voxel-anchored VisionPAD-like scene: voxel centres, raw decoder outputs and a feature volume."""
    g = torch.Generator().manual_seed(seed)
    X, Y, Z = dims
    centres = voxel_centres(lo, hi, dims).reshape(-1, 3)
    raw = torch.randn(centres.shape[0], 3 + 3 + 4 + 1 + 3, generator=g)
    return centres, raw, torch.randn(1, C, X, Y, Z, generator=g)


def decode(centres, raw, opacity_filter: bool = True):
    """The decoder's activations at the paper's constants (the Config defaults); colour sigmoid RGB."""
    cfg = Config()
    means, scales, quats, opac = activate(raw, centres, cfg.offset_scale, cfg.scale_min, cfg.scale_max, opacity_filter)
    return means, quats, scales, opac, torch.sigmoid(raw[:, 11:14])


REPO = Path(__file__).resolve().parent.parent


def run_isolated(args: list[str]) -> dict | None:
    """Run ``python args`` (e.g. ``-m benchmarks.render ...``) from the repository root in a fresh process; it
    prints one JSON line last. None when the process died (e.g. killed for memory on this 24 GB machine)."""
    out = subprocess.run([sys.executable] + args, capture_output=True, text=True, cwd=REPO)
    if out.returncode != 0:
        print(f"case {args[1:]} failed with exit {out.returncode}: {out.stderr[-300:]}", file=sys.stderr)
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
