"""The experiment's runs: one pre-training per pre-trained arm, then every (fraction, arm, seed) fine-tune, each
kept in OUT and reused on a re-run."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict
from pathlib import Path

import torch

from visionpad.config import make_config
from visionpad.io_utils import atomic_write_json, cached_json
from visionpad.machine import machine_description

from .. import build
from ..checkpoint import load_checkpoint, save_checkpoint
from ..demo_recipe import DEMO_LOSS_PRESET, DEMO_RECIPE
from ..finetune import run_finetune
from ..pretrain import run_pretrain
from ..tasks import finetune_task_names, get_task
from ..tasks.pretrain.evaluation import evaluate
from .convergence import converge_record
from .options import ARMS, SCHEDULES, ExperimentOptions, parse_unlabelled, schedule_values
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


def pretrain_config(steps: int, arm: str = "gs"):
    """The pre-training config of every arm: cpu-tiny, the demo recipe, ``steps`` steps on the train scenes."""
    return make_config("cpu-tiny", DEMO_RECIPE, loss_preset=DEMO_LOSS_PRESET, values={
        "train_split": "train", "max_steps": steps, "schedule_steps": steps, "seed": 0,
        **({"decoder": "volume"} if arm == "volume" else {})})


def pretrain_once(pcfg, shards: Path, pt_dir: Path, what: str, stage) -> Path:
    """PT_DIR/checkpoints/last.pt of one pre-training, kept when it has finished its steps, else resumed."""
    pt_last = pt_dir / "checkpoints" / "last.pt"
    if pt_last.exists() and load_checkpoint(pt_last)["step"] >= pcfg.max_steps:
        stage(f"pretrain ({what}): finished, kept ({pt_last})")
    else:
        stage(f"pretrain ({what}): {pcfg.max_steps} steps on the train scenes")
        # resumes; a folder without last.pt holds only an interrupted start
        run_pretrain(pcfg, str(shards), str(pt_dir), resume=pt_last.exists(), overwrite=True)
    return pt_last


def pretrain_arms(opt: ExperimentOptions, out: Path, shards: Path, stage) -> tuple[dict, dict]:
    """({init name: last.pt} of the pre-trained arms, {depth key: its val depth evaluation}): each arm pre-trained
    once on every train scene, no labels, and its rendered depth beside an untrained encoder's."""
    checkpoints, depth = {}, {}
    for arm in [a for a in opt.arms if a != "scratch"]:
        pcfg = pretrain_config(opt.pretrain_steps, arm)
        pt_last = pretrain_once(pcfg, shards, out / ("pretrain" if arm == "gs" else f"pretrain_{arm}"), arm, stage)
        checkpoints[ARMS[arm]] = pt_last
        arm_tag = "" if arm == "gs" else f"_{arm}"
        depth["untrained" + arm_tag] = untrained_depth(out, shards, pcfg, arm_tag)
        depth["pretrained" + arm_tag] = cached_json(out / f"depth_pretrained{arm_tag}.json",
                                                    lambda c=pt_last: evaluate(c, str(shards), split="val"))
    return checkpoints, depth


def untrained_depth(out: Path, shards: Path, pcfg, arm_tag: str = "") -> dict:
    """The val depth evaluation of the arm's seeded, untrained model (the reference of every pre-training)."""
    torch.manual_seed(pcfg.seed)
    untrained = out / f"pretrain{arm_tag}_untrained.pt"
    if not untrained.exists():
        save_checkpoint(untrained, {"model": build.pretrain_model(pcfg).state_dict(), "config": pcfg.to_dict()})
    return cached_json(out / f"depth_untrained{arm_tag}.json", lambda: evaluate(untrained, str(shards), split="val"))


def pretrain_unlabelled(opt: ExperimentOptions, out: Path, shards: Path, stage) -> tuple[dict, list, dict | None]:
    """The unlabelled arms (:mod:`.unlabelled`): their checkpoints, records (world, disjointness, cost, losses,
    rendered depth on the labelled world's val scenes) and the untrained model's depth evaluation beside them."""
    if not pretraining_runs(opt):
        return {}, [], None

    def pretrain(world_shards, folder, steps, what):
        return pretrain_once(pretrain_config(steps), world_shards, folder, what, stage)

    checkpoints, records = unlabelled_arms(opt, out, out / "data" / "synth", shards, pretrain,
                                           lambda c: evaluate(c, str(shards), split="val"), stage)
    return checkpoints, records, untrained_depth(out, shards, pretrain_config(opt.pretrain_steps))


def finetune_one(opt: ExperimentOptions, shards: Path, rd: Path, cfg, stage) -> dict:
    """One fine-tune (resumed when its folder holds one) scored on the val split by the task's evaluation."""
    task = get_task(opt.task)
    stage(f"finetune {rd.name}")
    t = time.time()
    s = run_finetune(cfg, str(shards), str(rd), resume=(rd / "checkpoints" / "last.pt").exists(), overwrite=True)
    train_s = time.time() - t
    # converge: the checkpoint the held-out scenes chose; scored on the val split it never saw
    ck = rd / "checkpoints" / ("best.pt" if opt.converge else "last.pt")
    r = task.evaluate(ck, str(shards), "val", pictures=2)
    extra = converge_record(opt.task, cfg, str(shards), rd, s) if opt.converge else {}
    return {"steps": s["steps"], "train_s": train_s, **{k: r[k] for k, _ in task.result_keys},
            "scenes": json.loads((rd / "scenes.json").read_text())["scene_names"], **extra}


def finetune_runs(opt: ExperimentOptions, out: Path, shards: Path, checkpoints: dict, stage) -> list[dict]:
    """Every (fraction, arm, seed) fine-tune: the arms of ``opt.arms``, then the unlabelled ones of
    ``checkpoints``."""
    task, runs = get_task(opt.task), []
    inits = [ARMS[a] for a in opt.arms] + [i for i in checkpoints if parse_unlabelled(i)]
    for frac in opt.fractions:
        for init in inits:
            for seed in opt.seeds:
                tag = f"{task.tag}_{frac:g}_{init}_s{seed}"
                rd = out / f"finetune{opt.suffix}" / tag
                cfg = make_config("cpu-tiny", [*DEMO_RECIPE, *opt.finetune_overrides], values={
                    "task": opt.task, "init": str(checkpoints.get(init, "scratch")), "subset": frac, "seed": seed,
                    "train_split": "train", "preview_every": 0, "log_every": 20, **schedule_values(opt)})
                runs.append({"fraction": frac, "init": init, "seed": seed,
                             **cached_json(out / f"finetune{opt.suffix}" / f"{tag}.json",
                                           lambda cfg=cfg, rd=rd: finetune_one(opt, shards, rd, cfg, stage))})
    return runs


def run_experiment(opt: ExperimentOptions, stage=None) -> dict:
    stage = stage or (lambda s: logger.info("%s", s))
    check_options(opt)
    out = Path(opt.out)
    t0 = time.time()
    shards = prepare_world(opt, out, stage)
    timing = {"data_s": time.time() - t0}
    t0 = time.time()
    checkpoints, depth = pretrain_arms(opt, out, shards, stage)
    unlabelled_checkpoints, unlabelled, untrained = pretrain_unlabelled(opt, out, shards, stage)
    checkpoints.update(unlabelled_checkpoints)
    if untrained is not None:
        depth.setdefault("untrained", untrained)
    timing["pretrain_s"] = time.time() - t0
    t0 = time.time()
    runs = finetune_runs(opt, out, shards, checkpoints, stage)
    timing["finetune_s"] = time.time() - t0
    res = {"options": asdict(opt), "machine": machine_description(), "timing_s": timing, "depth": {
        k: v["depth_lidar"]["metric"]["abs_rel"] for k, v in depth.items()}, "runs": runs}
    if unlabelled:
        res["unlabelled"] = unlabelled
    if "gs" not in opt.arms:  # the report's depth line names the Gaussian arm's figures
        res["depth"].setdefault("pretrained", float("nan"))
        res["depth"].setdefault("untrained", float("nan"))
    atomic_write_json(out / f"results{opt.suffix}.json", res)
    png = f"{get_task(opt.task).headline[0].lower()}_vs_labels{opt.suffix}.png"
    plot(res, out / png)
    if opt.converge:
        plot_curves(res, out / "validation_curves.png")
    if unlabelled:
        plot_unlabelled(res, out / f"{get_task(opt.task).headline[0].lower()}_vs_pretrain_scenes{opt.suffix}.png")
    write_report(res, out / f"report{opt.suffix}.md", png)
    return res
