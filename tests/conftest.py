"""Shared fixtures: one small synthetic world and its shards per test session (CPU, seconds)."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("OMP_NUM_THREADS", "2")
# the per-machine cache of verified shard hashes lives in a fresh folder for every test session
os.environ["VISIONPAD_CACHE"] = __import__("tempfile").mkdtemp(prefix="visionpad-cache-")
torch.set_num_threads(2)

TINY = dict(scenes=6, seconds=1.5, width=64, height=36, seed=3, supersample=1, drop_prob=0.08,
            occ_min=(-16.0, -16.0, -2.0), occ_max=(16.0, 16.0, 4.0), occ_voxel=1.0, occ3d=False)


def _world(tmp_path_factory, name, opts):
    from visionpad.synth import SynthOptions, generate

    root = tmp_path_factory.mktemp(name)
    generate(SynthOptions(out=str(root), workers=2, **opts))
    return root


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    return _world(tmp_path_factory, "synth", TINY)


@pytest.fixture(scope="session")
def nusc(synth_root):
    from nuscenes.nuscenes import NuScenes

    return NuScenes("v1.0-mini", str(synth_root), verbose=False)


@pytest.fixture(scope="session")
def shards(synth_root, tmp_path_factory):
    from visionpad.prep import PrepOptions, run_prep

    out = tmp_path_factory.mktemp("shards")
    # tiny shard size: one scene per shard, so multi-shard paths are exercised
    run_prep(PrepOptions(dataroot=str(synth_root), out=str(out), shard_size_mb=0.001, workers=1))
    return out


# a small v1.0-trainval world with all ten detection classes (built only by the tests that use it); no side
# streets: in 1.5 s scenes a side street takes most of the sidewalk (barriers, cycles) out of the one val scene


DET_WORLD = dict(version="v1.0-trainval", scenes=5, seconds=1.5, width=64, height=36, seed=11, supersample=1,
                 drop_prob=0.0, occ_min=(-8.0, -8.0, -2.0), occ_max=(8.0, 8.0, 4.0), occ_voxel=2.0,
                 all_classes=True, val_fraction=0.2, side_streets=0.0)


@pytest.fixture(scope="session")
def det_root(tmp_path_factory):
    return _world(tmp_path_factory, "detworld", DET_WORLD)


@pytest.fixture(scope="session")
def det_nusc(det_root):
    from nuscenes.nuscenes import NuScenes

    return NuScenes("v1.0-trainval", str(det_root), verbose=False)


@pytest.fixture(scope="session")
def det_shards(det_root, tmp_path_factory):
    from visionpad.prep import PrepOptions, run_prep

    out = tmp_path_factory.mktemp("detshards")
    run_prep(PrepOptions(dataroot=str(det_root), version="v1.0-trainval", out=str(out), workers=1))
    return out


@pytest.fixture(scope="session")
def occ_shards(det_root, tmp_path_factory):
    """The detection world's shards with its Occ3D labels (gts/, written by synth) carried in."""
    from visionpad.prep import PrepOptions, run_prep

    out = tmp_path_factory.mktemp("occshards")
    run_prep(PrepOptions(dataroot=str(det_root), version="v1.0-trainval", out=str(out), workers=1,
                         occ_root=str(det_root / "gts")))
    return out


# an eight-camera ring (CAMERA_0..7) beside the nuScenes six: a second rig for training streams
RING_WORLD = dict(scenes=3, seconds=1.5, width=64, height=36, seed=6, supersample=1, drop_prob=0.05, occ3d=False,
                  occ_min=(-8.0, -8.0, -2.0), occ_max=(8.0, 8.0, 4.0), occ_voxel=2.0, rig="ring8")


@pytest.fixture(scope="session")
def ring_shards(tmp_path_factory):
    from visionpad.prep import PrepOptions, run_prep

    root = _world(tmp_path_factory, "ring8", RING_WORLD)
    out = tmp_path_factory.mktemp("ringshards")
    run_prep(PrepOptions(dataroot=str(root), out=str(out), workers=1))
    return out
