"""The unlabelled-data axis: pre-training worlds larger than the labelled one, disjoint from it, each pre-trained with
a budget that grows with its size, whose encoders are then fine-tuned on the labelled world like every other arm.

* A pre-training world of N scenes is the same generator, world seed and version as the labelled world, but its
  scenes ``scenes .. scenes+N-1`` (``SynthOptions.scene_offset``): other content and tokens, named from the devkit's
  train split after every name the labelled world uses. :func:`check_disjoint` reads both worlds' tables and refuses
  a pre-training world that shares a scene name or a scene / sample / sample_data token with the labelled one.
* The budget rule (:func:`budget_steps`): steps = ``pretrain_steps_per_scene`` x N, by default the labelled world's
  own rate (``pretrain_steps`` over its train scenes), so every world is seen the same number of times. The second
  axis (``budget_scenes`` / ``budget_steps``) pre-trains one world for several step counts.
* Each run is kept in OUT/pretrain_unlabelled/<N>-<steps>/ and reused; its init name is ``u<N>-<steps>``.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from visionpad.io_utils import atomic_write_json
from visionpad.shards.index import INDEX_NAME, read_index
from visionpad.synth import SynthOptions, generate, world_matches
from visionpad.synth.writer import scene_names

from ...prep import PrepOptions, run_prep
from ..checkpoint import load_checkpoint
from .options import ExperimentOptions, unlabelled_init

# record keys of metrics.jsonl that are not loss terms
BOOKKEEPING = {"step", "epoch", "lr", "grad_norm", "skipped", "data_s", "step_s", "elapsed_s", "world_size",
               "accumulation", "samples_per_s", "images_per_s"}
LOSS_TAIL = 0.1   # the pre-training losses reported: their mean over the last 10 % of the steps


def labelled_train_scenes(opt: ExperimentOptions) -> int:
    """Train scenes of the labelled world (its names from the devkit's train split)."""
    from nuscenes.utils.splits import train

    names = set(train)
    return sum(n in names for n in scene_names(opt.scenes, "v1.0-trainval"))


def budget_steps(opt: ExperimentOptions, scenes: int) -> int:
    """Pre-training steps of an N-scene world under the budget rule."""
    rate = opt.pretrain_steps_per_scene or opt.pretrain_steps / labelled_train_scenes(opt)
    return max(1, int(round(rate * scenes)))


def pretraining_runs(opt: ExperimentOptions) -> list[tuple[int, int]]:
    """(scenes, steps) of every unlabelled pre-training: the size axis under the budget rule, then the budget axis."""
    runs = [(n, budget_steps(opt, n)) for n in opt.pretrain_scenes]
    runs += [(opt.budget_scenes, s) for s in opt.budget_steps if (opt.budget_scenes, s) not in runs]
    return runs


def world_options(opt: ExperimentOptions, root: Path, scenes: int) -> SynthOptions:
    """The pre-training world of ``scenes`` scenes: the labelled world's generator, seed, size and classes, its scenes
    after the labelled ones; no labels written (no Occ3D, no map expansion: pre-training reads images only)."""
    return SynthOptions(out=str(root), version="v1.0-trainval", scenes=scenes, seconds=opt.seconds, width=opt.width,
                        height=opt.height, seed=opt.world_seed, supersample=1, all_classes=True, occ_voxel=1.0,
                        occ3d=False, map_expansion=False, scene_offset=opt.scenes, workers=opt.workers)


def _tables(root: Path) -> dict[str, set]:
    v = root / "v1.0-trainval"
    rows = {t: json.loads((v / f"{t}.json").read_text()) for t in ("scene", "sample", "sample_data")}
    return {"scene name": {r["name"] for r in rows["scene"]},
            **{f"{t} token": {r["token"] for r in rows[t]} for t in rows}}


def check_disjoint(labelled_root: Path, root: Path) -> dict:
    """{"scenes", "names_shared", "tokens_shared", "tokens_checked"} of a pre-training world against the labelled
    world, read from both worlds' tables; ValueError naming the first shared name or token."""
    mine, theirs = _tables(root), _tables(labelled_root)
    for what, values in mine.items():
        shared = sorted(values & theirs[what])
        if shared:
            raise ValueError(f"the pre-training world {root} shares {len(shared)} {what}(s) with the labelled world "
                             f"{labelled_root} (first {shared[0]}): it must hold other scenes")
    return {"scenes": len(mine["scene name"]), "names_shared": 0, "tokens_shared": 0,
            "tokens_checked": sum(len(v) for k, v in mine.items() if k.endswith("token"))}


def _startup_s(shards: Path) -> float:
    """Seconds to open the pre-training world as the pre-training does (index, file checks, metadata, chains)."""
    from ...datasets.adjacent import AdjacentFrameDataset

    t = time.perf_counter()
    AdjacentFrameDataset(str(shards), split="train")
    return time.perf_counter() - t


def prepare_unlabelled_world(opt: ExperimentOptions, out: Path, labelled_root: Path, scenes: int, stage) -> tuple:
    """(shards, its record: disjointness check and costs) of the N-scene pre-training world, written when absent or
    stale (then its pre-training runs are removed too)."""
    base = out / "data" / f"unlabelled_{scenes}"
    root, shards, rec_path = base / "synth", base / "shards", base / "world.json"
    sopt = world_options(opt, root, scenes)
    rec = json.loads(rec_path.read_text()) if rec_path.exists() else {}
    if not world_matches(root, sopt):
        stale = [p for p in (shards, rec_path, *(out / "pretrain_unlabelled").glob(f"{scenes}-*"),
                             *(out / "pretrain_unlabelled").glob(f"depth_{scenes}-*.json")) if p.exists()]
        for p in stale:
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        stage(f"synth: pre-training world of {scenes} scenes (scenes {opt.scenes}..{opt.scenes + scenes - 1} of the "
              f"generator, no labels)")
        t = time.time()
        generate(sopt)
        rec = {"synth_s": time.time() - t}
    if not (shards / INDEX_NAME).exists():
        stage(f"prep: pre-training world of {scenes} scenes")
        t = time.time()
        run_prep(PrepOptions(dataroot=str(root), version="v1.0-trainval", out=str(shards), workers=opt.workers,
                             shard_size_mb=8.0))
        rec["prep_s"] = time.time() - t
        rec.pop("startup_s", None)
    if "startup_s" not in rec:
        idx = read_index(shards)
        rec.update(images=idx.num_images, keyframes=idx.num_keyframes,
                   shard_mb=sum(s.nbytes() for s in idx.shards) / 2**20, startup_s=_startup_s(shards))
        atomic_write_json(rec_path, rec)
    # checked on every run, not only when written: the labelled world may have been rebuilt since
    rec["disjoint"] = check_disjoint(labelled_root, root)
    return shards, rec


def pretrain_losses(metrics: Path) -> dict:
    """The mean of every loss term over the last LOSS_TAIL of a run's logged steps."""
    recs = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    recs = [r for r in recs if "step" in r and not r.get("skipped")]
    tail = recs[-max(1, int(round(LOSS_TAIL * len(recs)))):]
    keys = [k for k, v in tail[0].items() if k not in BOOKKEEPING and not k.startswith("val_")
            and isinstance(v, (int, float)) and not isinstance(v, bool)]
    return {k: sum(r[k] for r in tail) / len(tail) for k in keys if all(k in r for r in tail)}


def unlabelled_arms(opt: ExperimentOptions, out: Path, labelled_root: Path, labelled_shards: Path, pretrain,
                    evaluate, stage) -> tuple[dict, list]:
    """({init name: last.pt}, [record of each pre-training run]) of every unlabelled pre-training. ``pretrain(
    shards, folder, steps, what)`` trains one (kept when finished); ``evaluate(checkpoint, path)`` scores its
    rendered depth on the labelled world's val scenes (kept at ``path``)."""
    checkpoints, records = {}, []
    worlds: dict = {}
    for scenes, steps in pretraining_runs(opt):
        if scenes not in worlds:
            worlds[scenes] = prepare_unlabelled_world(opt, out, labelled_root, scenes, stage)
        shards, world = worlds[scenes]
        name = unlabelled_init(scenes, steps)
        folder = out / "pretrain_unlabelled" / f"{scenes}-{steps}"
        last = pretrain(shards, folder, steps, f"{scenes} unlabelled scenes")
        checkpoints[name] = last
        depth = evaluate(last, folder.parent / f"depth_{scenes}-{steps}.json")
        ck = load_checkpoint(last)
        records.append({"init": name, "scenes": scenes, "steps": steps, "world": world,
                        "pretrain_s": float(ck.get("elapsed_s", float("nan"))),
                        "pretrain_cpu_s": float(ck.get("cpu_s", float("nan"))),
                        "losses": pretrain_losses(folder / "metrics.jsonl"),
                        "depth_abs_rel": depth["depth_lidar"]["metric"]["abs_rel"],
                        "size_axis": scenes in opt.pretrain_scenes and steps == budget_steps(opt, scenes),
                        "budget_axis": scenes == opt.budget_scenes and steps in opt.budget_steps})
    return checkpoints, records
