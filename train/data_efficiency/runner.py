"""The experiment's runs: one pre-training per pre-trained arm, then every (fraction, arm, seed) fine-tune, each
kept in OUT and reused on a re-run."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict
from pathlib import Path

import torch

from visionpad.config import make_config, recipe
from visionpad.io_utils import atomic_write_bytes, atomic_write_json
from visionpad.machine import machine_description
from visionpad.safe_paths import is_name, redact
from visionpad.shards.index import read_index

from .. import build
from ..checkpoint import load_checkpoint, save_checkpoint
from ..demo_recipe import DEMO_RECIPE
from ..pretrain import run_pretrain
from ..tasks import finetune_task_names, get_task
from ..tasks.pretrain.evaluation import evaluate
from .grid import done, run_local, run_ray
from .keys import file_key, keep_folder_of, key_of, keyed_json
from .options import ARM_LABEL, ARMS, PRETRAIN_ARM, SCHEDULES, ExperimentOptions, parse_unlabelled, schedule_values
from .plots import plot, plot_curves, plot_unlabelled
from .report import write_report
from .unlabelled import pretraining_runs, unlabelled_arms
from .world import prepare_world

logger = logging.getLogger(__name__)


def check_options(opt: ExperimentOptions) -> None:
    if opt.task not in finetune_task_names():
        raise ValueError(f"task must be one of {finetune_task_names()}, got {opt.task!r}")
    if opt.schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {', '.join(SCHEDULES)}, got {opt.schedule!r}")
    unknown = [a for a in opt.arms if a not in ARMS]
    if unknown or not opt.arms:
        raise ValueError(f"arms must be among {', '.join(ARMS)}, got {', '.join(opt.arms) or 'none'}")
    if bool(opt.budget_steps) != bool(opt.budget_scenes):
        raise ValueError("the budget axis needs both budget_scenes and budget_steps")
    sizes = [*opt.pretrain_scenes, *([opt.budget_scenes] if opt.budget_steps else [])]
    if any(int(n) != n or n < 1 for n in sizes) or any(int(s) != s or s < 1 for s in opt.budget_steps):
        raise ValueError(f"pre-training scenes and budget steps must be positive whole numbers, got {sizes} / "
                         f"{list(opt.budget_steps)}")
    if sizes and "scratch" not in opt.arms:
        raise ValueError("the unlabelled pre-training arms are judged against scratch: arms must include scratch")
    from nuscenes.utils.splits import train

    if sizes and max(sizes) + opt.scenes > len(train):
        raise ValueError(f"a pre-training world of {max(sizes)} scenes after the labelled world's {opt.scenes} needs "
                         f"more than the devkit's {len(train)} train scene names")
    recipe(opt.pretrain_recipe)  # a ConfigError naming the recipes
    if sizes and opt.shards:
        raise ValueError("--pretrain-scenes makes synthetic worlds disjoint from the synthetic labelled world; with "
                         "--shards name your pre-trained encoders with --arm or --pretrain-shards")
    if len(opt.pretrain_shards) > 1:
        raise ValueError(f"--pretrain-shards takes one shard folder, got {len(opt.pretrain_shards)}: prepare several "
                         "dataroots into one with visionpad prep --dataroot A --dataroot B (or --collection)")
    names = [n for n, _ in opt.arm_specs] + ([PRETRAIN_ARM] if opt.pretrain_shards else [])
    for n in names:
        # an arm's name becomes part of its run folders' names: the one rule for names in paths
        if not is_name(n) or n in ARM_LABEL or n in ARMS or parse_unlabelled(n):
            raise ValueError(f"--arm {n!r}: an arm's name is one safe path component (safe_paths.is_name), not one "
                             f"of {', '.join(sorted({*ARMS, *ARM_LABEL}))}")
    if len(set(names)) != len(names):
        raise ValueError(f"--arm names must differ, got {', '.join(names)}")
    if names and "scratch" not in opt.arms:
        raise ValueError("the named arms are judged against scratch: arms must include scratch")


def pretrain_config(steps: int, arm: str = "gs", opt: ExperimentOptions | None = None):
    """The pre-training config of every pre-trained arm: ``opt.pretrain_preset`` (cpu-tiny) with the recipe
    ``opt.pretrain_recipe`` (measured), ``steps`` steps on the train scenes."""
    loss_preset, keys = recipe(opt.pretrain_recipe if opt else "measured")
    return make_config(opt.pretrain_preset if opt else "cpu-tiny", keys, loss_preset=loss_preset, values={
        "train_split": opt.train_split if opt else "train", "max_steps": steps, "schedule_steps": steps, "seed": 0,
        **({"decoder": "volume"} if arm == "volume" else {})})


def pretrain_once(pcfg, shards: Path, pt_dir: Path, what: str, stage) -> Path:
    """PT_DIR/checkpoints/last.pt of one pre-training, kept when the same config, code and shards made it and it
    has finished its steps, else resumed (an interrupted start of it) or made again (:mod:`.keys`)."""
    keep_folder_of(pt_dir, key_of(config=pcfg.to_dict(), data=read_index(shards).fingerprint), stage)
    pt_last = pt_dir / "checkpoints" / "last.pt"
    if pt_last.exists() and load_checkpoint(pt_last)["step"] >= pcfg.max_steps:
        stage(f"pretrain ({what}): finished, kept ({pt_last})")
    else:
        stage(f"pretrain ({what}): {pcfg.max_steps} steps on the train scenes")
        # resumes; a folder without last.pt holds only an interrupted start
        run_pretrain(pcfg, str(shards), str(pt_dir), resume=pt_last.exists(), overwrite=True)
    return pt_last


def depth_of(checkpoint: Path, shards: Path, split: str, path: Path) -> dict:
    """The rendered-depth evaluation of a pre-training checkpoint on ``split``, kept at ``path`` under its key."""
    return keyed_json(path, key_of(checkpoint=file_key(checkpoint), data=read_index(shards).fingerprint, split=split),
                      lambda: evaluate(checkpoint, str(shards), split=split))


def pretrain_arms(opt: ExperimentOptions, out: Path, shards: Path, stage) -> tuple[dict, dict]:
    """({init name: last.pt} of the pre-trained arms, {depth key: its val depth evaluation}): each arm pre-trained
    once on every train scene, no labels, and its rendered depth beside an untrained encoder's."""
    checkpoints, depth = {}, {}
    for arm in [a for a in opt.arms if a != "scratch"]:
        pcfg = pretrain_config(opt.pretrain_steps, arm, opt)
        pt_last = pretrain_once(pcfg, shards, out / ("pretrain" if arm == "gs" else f"pretrain_{arm}"), arm, stage)
        checkpoints[ARMS[arm]] = pt_last
        arm_tag = "" if arm == "gs" else f"_{arm}"
        split = eval_split_of(opt, shards)
        depth["untrained" + arm_tag] = untrained_depth(out, shards, pcfg, split, arm_tag)
        depth["pretrained" + arm_tag] = depth_of(pt_last, shards, split, out / f"depth_pretrained{arm_tag}.json")
    return checkpoints, depth


def untrained_depth(out: Path, shards: Path, pcfg, split: str = "val", arm_tag: str = "") -> dict:
    """The depth evaluation of the arm's seeded, untrained model (the reference of every pre-training)."""
    torch.manual_seed(pcfg.seed)
    untrained = out / f"pretrain{arm_tag}_untrained.pt"
    made = out / f"pretrain{arm_tag}_untrained.key"
    key = key_of(config=pcfg.to_dict())
    if not untrained.exists() or not made.exists() or made.read_text() != key:
        save_checkpoint(untrained, {"model": build.pretrain_model(pcfg).state_dict(), "config": pcfg.to_dict()})
        atomic_write_bytes(made, key.encode())
    return depth_of(untrained, shards, split, out / f"depth_untrained{arm_tag}.json")


def pretrain_unlabelled(opt: ExperimentOptions, out: Path, shards: Path, stage) -> tuple[dict, list, dict | None]:
    """The unlabelled arms (:mod:`.unlabelled`): their checkpoints, records (world, disjointness, cost, losses,
    rendered depth on the labelled world's val scenes) and the untrained model's depth evaluation beside them."""
    if not pretraining_runs(opt):
        return {}, [], None

    def pretrain(world_shards, folder, steps, what):
        return pretrain_once(pretrain_config(steps, opt=opt), world_shards, folder, what, stage)

    checkpoints, records = unlabelled_arms(opt, out, out / "data" / "synth", shards, pretrain,
                                           lambda c, path: depth_of(c, shards, "val", path), stage)
    return checkpoints, records, untrained_depth(out, shards, pretrain_config(opt.pretrain_steps, opt=opt))


def user_arms(opt: ExperimentOptions, out: Path, stage) -> tuple[dict, dict, dict]:
    """The arms the user names (``arm_specs``) and the one ``pretrain_shards`` pre-trains: ({init: checkpoint or
    ""}, {init: config values of its fine-tunes}, {init: depth evaluation of a pre-training checkpoint})."""
    from ..encoder_init import InitError, encoder_settings

    specs = list(opt.arm_specs)
    if opt.pretrain_shards:
        pcfg = pretrain_config(opt.pretrain_steps, "gs", opt)  # on the train split of that folder
        last = pretrain_once(pcfg, Path(opt.pretrain_shards[0]), out / f"pretrain_{PRETRAIN_ARM}",
                             f"{PRETRAIN_ARM}: {opt.pretrain_shards[0]}", stage)
        specs.append((PRETRAIN_ARM, str(last)))
    checkpoints, values, presets = {}, {}, {}
    for name, source in specs:
        if source.startswith("backbone_init="):
            checkpoints[name], values[name] = "", {"backbone_init": source.split("=", 1)[1]}
            continue
        try:
            presets[name], enc = encoder_settings(source)
        except InitError as e:
            raise ValueError(f"--arm {name}: {e}") from None
        checkpoints[name], values[name] = source, enc
    encoders = {json.dumps(v, sort_keys=True) for n, v in values.items() if checkpoints[n]}
    if len(encoders) > 1:
        raise ValueError("the arms' checkpoints have different encoder settings: scratch and every arm must share one "
                         "encoder (" + ", ".join(f"{n}: {presets[n]}" for n in presets) + ")")
    return checkpoints, values, presets


def finetune_config(opt: ExperimentOptions, checkpoint: str, frac: float, seed: int, arm_values: dict,
                    encoder: dict, preset: str):
    """One fine-tune's config: the preset, the demo recipe's keys and the user's overrides; the arm's encoder."""
    return make_config(preset, [*DEMO_RECIPE, *opt.finetune_overrides], values={
        **encoder, **arm_values, "task": opt.task, "init": checkpoint or "scratch", "subset": frac, "seed": seed,
        "train_split": opt.train_split, "preview_every": 0, "log_every": 20,
        **({"threads": opt.threads} if opt.threads else {}), **schedule_values(opt)})


def finetune_jobs(opt: ExperimentOptions, out: Path, shards: Path, checkpoints: dict, arm_values: dict | None = None,
                  presets: dict | None = None) -> list[dict]:
    """Every (fraction, arm, seed) fine-tune as a job (:mod:`.grid`): the arms of ``opt.arms``, the unlabelled ones,
    then the user's (``arm_values``)."""
    task, jobs = get_task(opt.task), []
    arm_values, presets = arm_values or {}, presets or {}
    inits = [ARMS[a] for a in opt.arms] + [i for i in checkpoints if parse_unlabelled(i)] + list(arm_values)
    # scratch and the backbone_init arms get the encoder of the user's checkpoints (one, checked), else the preset's
    encoder = next((v for n, v in arm_values.items() if checkpoints.get(n)), {})
    preset = opt.pretrain_preset if not presets else next(iter(presets.values()))
    fp, eval_split = read_index(shards).fingerprint, eval_split_of(opt, shards)
    for frac in opt.fractions:
        for init in dict.fromkeys(inits):
            for seed in opt.seeds:
                tag = f"{task.tag}_{frac:g}_{init}_s{seed}"
                ck = str(checkpoints.get(init, ""))
                cfg = finetune_config(opt, ck, frac, seed, arm_values.get(init, {}), encoder, preset)
                made = {**cfg.to_dict(), "init": file_key(ck) if ck else "scratch"}
                if cfg.backbone_init:
                    made["backbone_init"] = file_key(cfg.backbone_init)
                jobs.append({"task": opt.task, "shards": str(shards), "folder": str(out / f"finetune{opt.suffix}" / tag),
                             "json": str(out / f"finetune{opt.suffix}" / f"{tag}.json"), "config": cfg.to_dict(),
                             "converge": opt.converge, "eval_split": eval_split, "fraction": frac, "init": init,
                             "seed": seed, "key": key_of(config=made, data=fp, eval_split=eval_split)})
    return jobs


def prepare(opt: ExperimentOptions, stage) -> dict:
    """Everything before the fine-tunes (data, pre-trainings, depth), and the fine-tune jobs: {"shards", "jobs",
    "depth", "unlabelled", "timing", "arm_sources"}."""
    check_options(opt)
    out = Path(opt.out)
    t0 = time.time()
    shards = Path(opt.shards) if opt.shards else prepare_world(opt, out, stage)
    if opt.shards:
        check_user_shards(opt)
    timing = {"data_s": time.time() - t0}
    t0 = time.time()
    checkpoints, depth = pretrain_arms(opt, out, shards, stage)
    unlabelled_checkpoints, unlabelled, untrained = pretrain_unlabelled(opt, out, shards, stage)
    checkpoints.update(unlabelled_checkpoints)
    if untrained is not None:
        depth.setdefault("untrained", untrained)
    mine, values, presets = user_arms(opt, out, stage)
    checkpoints.update({n: c for n, c in mine.items() if c})
    timing["pretrain_s"] = time.time() - t0
    return {"shards": shards, "jobs": finetune_jobs(opt, out, shards, checkpoints, values, presets), "depth": depth,
            "unlabelled": unlabelled, "timing": timing,
            "arm_sources": {n: src for n, src in opt.arm_specs} | ({PRETRAIN_ARM: str(mine[PRETRAIN_ARM])}
                                                                   if PRETRAIN_ARM in mine else {})}


def eval_split_of(opt: ExperimentOptions, shards) -> str:
    """The split the fine-tunes are scored on: ``eval_split``, else the shards' val split (ValueError without one)."""
    from visionpad.shards.splits import default_splits

    split = opt.eval_split or default_splits(str(shards))[1]
    if not split:
        raise ValueError(f"{opt.shards or shards}: no val split in these shards' version or splits.json: pass "
                         "--eval-split")
    return split


def check_user_shards(opt: ExperimentOptions) -> None:
    """A user's shard folder: readable, its splits known, the labels the task needs present (one line otherwise)."""
    from visionpad.shards.splits import index_split, resolve_train_split

    idx = read_index(opt.shards)
    names = {n for sh in idx.shards for n in sh.scene_names}
    try:
        train = resolve_train_split(opt.train_split, opt.shards)
    except ValueError as e:
        raise ValueError(f"--train-split: {e}") from None
    for what, split in (("--train-split", train), ("--eval-split", eval_split_of(opt, opt.shards))):
        if split is None or split == "all":
            continue
        try:
            want = index_split(idx, split)
        except (KeyError, ValueError) as e:
            raise ValueError(f"{opt.shards}: {what} {split!r}: {e}") from None
        if want is not None and not (set(want) & names):
            raise ValueError(f"{opt.shards}: {what} {split!r} names none of the shards' {len(names)} scenes")
    if opt.task == "occupancy" and idx.occupancy is None:
        raise ValueError(f"{opt.shards}: no occupancy labels in these shards (prep with --occ-root): --task occupancy "
                         "needs them")
    if opt.task == "map" and idx.map is None:
        raise ValueError(f"{opt.shards}: no map layers in these shards (a dataroot with maps/expansion): --task map "
                         "needs them")


def gather(opt: ExperimentOptions, prepared: dict, runs: list[dict]) -> dict:
    """The results, their figures and OUT/report*.md from the finished runs."""
    out = Path(opt.out)
    res = {"options": asdict(opt), "machine": machine_description(), "timing_s": prepared["timing"],
           "depth": {k: v["depth_lidar"]["metric"]["abs_rel"] for k, v in prepared["depth"].items()},
           "runs": [{"fraction": j["fraction"], "init": j["init"], "seed": j["seed"], **r}
                    for j, r in zip(prepared["jobs"], runs)]}
    if opt.shards:
        idx = read_index(opt.shards)
        res["data"] = {"shards": redact(opt.shards), "fingerprint": idx.fingerprint, "version": idx.source.version,
                       "eval_split": eval_split_of(opt, opt.shards),
                       "scenes": sum(len(sh.scenes) for sh in idx.shards), "keyframes": idx.num_keyframes,
                       "arms": prepared["arm_sources"]}
    if prepared["unlabelled"]:
        res["unlabelled"] = prepared["unlabelled"]
    if "gs" not in opt.arms:  # the report's depth line names the Gaussian arm's figures
        res["depth"].setdefault("pretrained", float("nan"))
        res["depth"].setdefault("untrained", float("nan"))
    atomic_write_json(out / f"results{opt.suffix}.json", res)
    png = f"{get_task(opt.task).headline[0].lower()}_vs_labels{opt.suffix}.png"
    plot(res, out / png)
    if opt.converge:
        plot_curves(res, out / "validation_curves.png")
    if prepared["unlabelled"]:
        plot_unlabelled(res, out / f"{get_task(opt.task).headline[0].lower()}_vs_pretrain_scenes{opt.suffix}.png")
    write_report(res, out / f"report{opt.suffix}.md", png)
    return res


def run_experiment(opt: ExperimentOptions, stage=None, executor: str = "local", ray_address: str | None = None,
                   ray_cpus: float = 1.0, ray_gpus: float = 0.0) -> dict:
    """Prepare, run every fine-tune not yet done (``executor``: local | ray, :mod:`.grid`), gather the report."""
    stage = stage or (lambda s: logger.info("%s", s))
    prepared = prepare(opt, stage)
    t0 = time.time()
    if executor == "ray":
        runs = run_ray(prepared["jobs"], ray_address, ray_cpus, ray_gpus, stage)
    elif executor == "local":
        runs = run_local(prepared["jobs"], stage)
    else:
        raise ValueError(f"executor must be local or ray, got {executor!r}")
    prepared["timing"]["finetune_s"] = time.time() - t0
    return gather(opt, prepared, runs)


def gather_finished(opt: ExperimentOptions, stage=None) -> dict:
    """``--gather``: the report from the finished result JSONs of a planned grid; ValueError naming the missing."""
    prepared = prepare(opt, stage or (lambda s: logger.info("%s", s)))
    runs = [done(j) for j in prepared["jobs"]]
    missing = [Path(j["folder"]).name for j, r in zip(prepared["jobs"], runs) if r is None]
    if missing:
        raise ValueError(f"{len(missing)} of {len(runs)} runs are not finished (first {missing[0]}): run their plan "
                         "lines, then --gather")
    prepared["timing"]["finetune_s"] = float("nan")
    return gather(opt, prepared, runs)
