"""The experiment's world: a v1.0-trainval synthetic world with every detection class and its map expansion (Occ3D
labels where the task needs them), prepared into shards; a world written by other options or by an earlier toolkit
is written again, and everything derived from it removed."""

from __future__ import annotations

import shutil
from dataclasses import asdict
from pathlib import Path

from visionpad.io_utils import atomic_write_bytes
from visionpad.shards.index import INDEX_NAME
from visionpad.synth import SynthOptions, generate, world_matches
from visionpad.synth.gt import readme_path

from ...prep import PrepOptions, run_prep
from .keys import file_key, key_of
from .options import ExperimentOptions


def prepare_world(opt: ExperimentOptions, out: Path, stage) -> Path:
    """The shards of the experiment's world (written when absent or stale)."""
    occupancy = opt.task == "occupancy"
    root, shards = out / "data" / "synth", out / "data" / "shards"
    sopt = SynthOptions(out=str(root), version="v1.0-trainval", scenes=opt.scenes, seconds=opt.seconds,
                        width=opt.width, height=opt.height, seed=opt.world_seed, supersample=1, all_classes=True,
                        occ_voxel=1.0, occ3d=occupancy, workers=opt.workers)
    if not world_matches(root, sopt):
        stale = sorted({p for p in (shards, out / "pretrain", *out.glob("finetune*"), *out.glob("pretrain_*"),
                                    *out.glob("depth_*.json")) if p.exists()})
        if stale:  # everything after the world is derived from it: a new world starts them again
            stage(f"the world of {out} is rebuilt (other options or toolkit): removing what was derived from the "
                  f"earlier one ({', '.join(p.name for p in stale)})")
            for p in stale:
                shutil.rmtree(p) if p.is_dir() else p.unlink()
        stage(f"synth: {opt.scenes} scenes x {opt.seconds} s, all detection classes, v1.0-trainval"
              + (", Occ3D labels" if occupancy else ""))
        generate(sopt)
    popt = PrepOptions(dataroot=str(root), version="v1.0-trainval", out=str(shards), workers=opt.workers,
                       shard_size_mb=8.0, occ_root=str(root / "gts") if occupancy else None)
    # the shards are keyed by the world they were made from and the prep (its options and the code version)
    made, key = out / "data" / "shards.made_by", key_of(world=file_key(readme_path(root)), prep=shard_options(popt))
    if shards.exists() and (not made.exists() or made.read_text() != key):
        stage(f"{shards}: made from another world or by other code: prepared again")
        shutil.rmtree(shards)
    if not (shards / INDEX_NAME).exists():
        stage("prep")
        run_prep(popt)
        atomic_write_bytes(made, key.encode())
    return shards


def shard_options(popt: PrepOptions) -> dict:
    """The prep options that change a shard's bytes (not where it is written, nor how many workers)."""
    where = ("out", "workers", "dataroot", "occ_root", "staging", "executor", "ray_address")
    return {k: v for k, v in asdict(popt).items() if k not in where} | {"occupancy": popt.occ_root is not None}
