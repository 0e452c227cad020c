"""Shared helpers for the benchmarks: the nuScenes camera rig, a voxel-anchored scene, peak memory."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys

import numpy as np
import torch

from visionpad.conventions import CAMERA_CHANNELS
from visionpad.geometry.camera import K_opencv_to_raster
from visionpad.geometry.poses import pose_matrix_np
from visionpad.synth import rig


def machine() -> str:
    from visionpad.train.report import machine_description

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
    """A voxel-anchored VisionPAD-like scene: a feature volume and the activations of the decoder."""
    g = torch.Generator().manual_seed(seed)
    X, Y, Z = dims
    vs = [(h - l) / d for l, h, d in zip(lo, hi, dims)]
    axes = [torch.tensor(l) + (torch.arange(d) + 0.5) * v for l, d, v in zip(lo, dims, vs)]
    centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    N = centres.shape[0]
    raw = torch.randn(N, 3 + 3 + 4 + 1 + 3, generator=g)
    return centres, raw, torch.randn(1, C, X, Y, Z, generator=g)


def decode(centres, raw):
    """The paper's activations (offset, scale, quaternion, tanh opacity, colour)."""
    means = centres + (torch.sigmoid(raw[:, :3]) - 0.5) * 0.25
    scales = 0.1 + 0.4 * torch.sigmoid(raw[:, 3:6])
    quats = raw[:, 6:10]
    opac = torch.tanh(raw[:, 10])
    colors = torch.sigmoid(raw[:, 11:14])
    return means, quats, scales, opac, colors


def run_isolated(args: list[str]) -> dict | None:
    """Run ``python <this script> args`` in a fresh process; it prints one JSON line last.
    None when the process died (e.g. killed for memory on this 24 GB machine)."""
    out = subprocess.run([sys.executable] + args, capture_output=True, text=True)
    if out.returncode != 0:
        print(f"case {args[1:]} failed with exit {out.returncode}: {out.stderr[-300:]}", file=sys.stderr)
        return None
    return json.loads(out.stdout.strip().splitlines()[-1])


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
