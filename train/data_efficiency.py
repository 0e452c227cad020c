"""The data-efficiency experiment (the paper's Table 5 protocol) as one resumable command, for detection,
semantic occupancy or BEV map segmentation (``task``).

1. A ``v1.0-trainval`` synthetic world with all ten detection classes and its map expansion (val scenes follow the
   devkit's val split) and, for occupancy, its Occ3D labels, prepared into shards.
2. Pre-training once on every train scene (no labels), cpu-tiny.
3. Fine-tuning at each label fraction from the pre-trained encoder and from scratch (the same seeded
   initialisation otherwise), for every seed, with the same schedule policy for every run:
   ``epochs`` = the same number of passes over each fraction's scenes (the paper's protocol), or
   ``steps`` = the same number of optimizer steps.
4. On the val scenes: detection, ``DetectionEval`` (official ranges, and clipped to the grid's reach);
   occupancy, the Occ3D mIoU (inside the model's grid, and over the whole Occ3D grid); map, BEVFusion's mIoU and
   UniAD's lanes IoU (inside the model's grid, and over the whole canvas); and the
   pre-trained encoder's rendered depth vs an untrained one's.

Every finished piece is kept in OUT (world, shards, runs, per-run metrics JSON): re-running the
command continues where it stopped (a finished pre-training is kept as it is). Writes OUT/report.md,
OUT/results.json and OUT/<metric>_vs_labels.png.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from visionpad.config import make_config
from visionpad.io_utils import atomic_write_bytes, atomic_write_json, cached_json
from visionpad.shards.index import INDEX_NAME, read_index
from visionpad.synth import SynthOptions, generate

from ..prep import PrepOptions, run_prep
from . import build
from .checkpoint import load_checkpoint, save_checkpoint
from .demo import DEMO_LOSS_PRESET, DEMO_RECIPE, _synth_done
from .evaluate import evaluate
from .evaluate_detection import evaluate_detection
from .evaluate_map import evaluate_map
from .evaluate_occupancy import evaluate_occupancy
from .finetune import run_finetune
from .pretrain import run_pretrain
from .report import machine_description

logger = logging.getLogger(__name__)
TP_COLUMNS = (("mATE", "trans_err"), ("mASE", "scale_err"), ("mAOE", "orient_err"), ("mAVE", "vel_err"),
              ("mAAE", "attr_err"))
TASKS = ("detection", "occupancy", "map")
# per task: (result views: key, what it scores), the headline metrics (verdicts and plot), the tag prefix
VIEWS = {"detection": (("clipped", "class ranges clipped to the grid's reach (the model cannot see farther)"),
                       ("official", "detection_cvpr_2019 as defined (ranges up to 50 m)")),
         "occupancy": (("model_grid", "camera-visible voxels inside the model's grid (it cannot see farther)"),
                       ("occ3d", "camera-visible voxels of the whole Occ3D grid (outside the model's grid: free)")),
         "map": (("model_grid", "canvas cells inside the model's grid (it cannot see farther)"),
                 ("whole_canvas", "the whole canvas (outside the model's grid nothing is predicted)"))}
HEADLINE = {"detection": ("NDS", "mAP"), "occupancy": ("mIoU", "IoU_geo"), "map": ("mIoU", "lanes_IoU")}
TAG = {"detection": "det", "occupancy": "occ", "map": "map"}
EVALUATE = {"detection": evaluate_detection, "occupancy": evaluate_occupancy, "map": evaluate_map}
MAP_CLASS_COLUMNS = ("drivable_area", "ped_crossing", "walkway", "stop_line", "divider")


def task_metrics(task: str, m: dict) -> dict:
    """The table's columns of one run's result view."""
    if task == "detection":
        return {"NDS": m["nds"], "mAP": m["map"], **{name: m["tp_errors"][k] for name, k in TP_COLUMNS
                                                    if k in m["tp_errors"]}}
    if task == "map":
        b, u = m["bevfusion"], m["uniad"]["iou"]
        return {"mIoU": b["miou"], "lanes_IoU": u["lanes"], "drivable_IoU_uniad": u["drivable"],
                **{c: b["iou_per_class"][c] for c in MAP_CLASS_COLUMNS}}
    return {"mIoU": m["miou"], "IoU_geo": m["geometry_iou"], "IoU_free": m["free_iou"]}


@dataclass
class ExperimentOptions:
    out: str = "runs/data_efficiency"
    task: str = "detection"           # detection | occupancy | map
    scenes: int = 24                  # 6 val + 18 train: 10 % of the train scenes is 2 scenes
    seconds: float = 4.0
    width: int = 160
    height: int = 90
    world_seed: int = 0
    pretrain_steps: int = 800
    fractions: tuple = (0.1, 0.25, 0.5, 1.0)
    seeds: tuple = (0, 1, 2)
    schedule: str = "epochs"          # epochs | steps
    epochs: int = 3                   # schedule=epochs: passes over each fraction's labelled scenes
    steps: int = 150                  # schedule=steps: optimizer steps of every fine-tune
    workers: int = 2
    finetune_overrides: tuple = ("bev_rot_deg=10", "bev_flip=true")


def run_experiment(opt: ExperimentOptions, stage=None) -> dict:
    stage = stage or (lambda s: logger.info("%s", s))
    if opt.task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {opt.task!r}")
    occupancy = opt.task == "occupancy"
    if opt.schedule not in ("epochs", "steps"):
        raise ValueError(f"schedule must be 'epochs' or 'steps', got {opt.schedule!r}")
    out = Path(opt.out)
    root, shards = out / "data" / "synth", out / "data" / "shards"
    t0 = time.time()
    sopt = SynthOptions(out=str(root), version="v1.0-trainval", scenes=opt.scenes, seconds=opt.seconds,
                        width=opt.width, height=opt.height, seed=opt.world_seed, supersample=1, all_classes=True,
                        occ_voxel=1.0, occ3d=occupancy, workers=opt.workers)
    if not _synth_done(root, sopt):
        stale = [p for p in (shards, out / "pretrain", out / "pretrain_untrained.pt", out / "finetune",
                             *out.glob("depth_*.json")) if p.exists()]
        if stale:  # everything after the world is derived from it: a new world starts them again
            stage(f"the world of {out} is rebuilt (other options or toolkit): removing what was derived from the "
                  f"earlier one ({', '.join(p.name for p in stale)})")
            for p in stale:
                shutil.rmtree(p) if p.is_dir() else p.unlink()
        stage(f"synth: {opt.scenes} scenes x {opt.seconds} s, all detection classes, v1.0-trainval"
              + (", Occ3D labels" if occupancy else ""))
        generate(sopt)
    if not (shards / INDEX_NAME).exists() or (occupancy and read_index(shards).occupancy is None):
        stage("prep")
        run_prep(PrepOptions(dataroot=str(root), version="v1.0-trainval", out=str(shards), workers=opt.workers,
                             shard_size_mb=8.0, occ_root=str(root / "gts") if occupancy else None))
    timing = {"data_s": time.time() - t0}
    # -- pre-training once, on every train scene, no labels
    t0 = time.time()
    pcfg = make_config("cpu-tiny", ["train_split=train", f"max_steps={opt.pretrain_steps}",
                                    f"schedule_steps={opt.pretrain_steps}", "seed=0", *DEMO_RECIPE],
                       loss_preset=DEMO_LOSS_PRESET)
    pt_dir = out / "pretrain"
    pt_last = pt_dir / "checkpoints" / "last.pt"
    if pt_last.exists() and load_checkpoint(pt_last)["step"] >= opt.pretrain_steps:
        stage(f"pretrain: finished, kept ({pt_last})")
    else:
        stage(f"pretrain: {opt.pretrain_steps} steps on the train scenes")
        # resumes; a folder without last.pt holds only an interrupted start
        run_pretrain(pcfg, str(shards), str(pt_dir), resume=pt_last.exists(), overwrite=True)
    torch.manual_seed(pcfg.seed)
    untrained = out / "pretrain_untrained.pt"
    if not untrained.exists():
        save_checkpoint(untrained, {"model": build.pretrain_model(pcfg).state_dict(), "config": pcfg.to_dict()})
    depth = {k: cached_json(out / f"depth_{k}.json", lambda c=c: evaluate(c, str(shards), split="val"))
             for k, c in (("untrained", untrained), ("pretrained", pt_last))}
    timing["pretrain_s"] = time.time() - t0
    # -- fine-tune every (fraction, init, seed)
    t0 = time.time()
    runs = []
    for frac in opt.fractions:
        for init in ("pretrained", "scratch"):
            for seed in opt.seeds:
                tag = f"{TAG[opt.task]}_{frac:g}_{init}_s{seed}"
                rd = out / "finetune" / tag
                sched = [f"epochs={opt.epochs}"] if opt.schedule == "epochs" else [f"max_steps={opt.steps}",
                                                                                  f"schedule_steps={opt.steps}"]
                cfg = make_config("cpu-tiny", [*DEMO_RECIPE, f"task={opt.task}",
                                               f"init={pt_last if init == 'pretrained' else 'scratch'}",
                                               f"subset={frac}", f"seed={seed}", "train_split=train", "preview_every=0",
                                               "log_every=20", *sched, *opt.finetune_overrides])

                def one(cfg=cfg, rd=rd, tag=tag):
                    stage(f"finetune {tag}")
                    t = time.time()
                    s = run_finetune(cfg, str(shards), str(rd), resume=(rd / "checkpoints" / "last.pt").exists(),
                                     overwrite=True)
                    train_s = time.time() - t
                    ck = rd / "checkpoints" / "last.pt"
                    r = EVALUATE[opt.task](ck, str(shards), "val", pictures=2)
                    return {"steps": s["steps"], "train_s": train_s, **{k: r[k] for k, _ in VIEWS[opt.task]},
                            "scenes": json.loads((rd / "scenes.json").read_text())["scene_names"]}

                runs.append({"fraction": frac, "init": init, "seed": seed, **cached_json(out / "finetune" / f"{tag}.json", one)})
    timing["finetune_s"] = time.time() - t0
    res = {"options": asdict(opt), "machine": machine_description(), "timing_s": timing, "depth": {
        k: v["depth_lidar"]["metric"]["abs_rel"] for k, v in depth.items()}, "runs": runs}
    atomic_write_json(out / "results.json", res)
    plot(res, out / f"{HEADLINE[opt.task][0].lower()}_vs_labels.png")
    write_report(res, out / "report.md")
    return res


def _task(res: dict) -> str:
    return res.get("options", {}).get("task", "detection")


def summarise(res: dict, key: str | None = None) -> dict:
    """{(fraction, init): {metric: (mean, std, n)}} over seeds, of result view ``key`` (default the first)."""
    task = _task(res)
    key = key or VIEWS[task][0][0]
    groups = {}
    for r in res["runs"]:
        groups.setdefault((r["fraction"], r["init"]), []).append(task_metrics(task, r[key]))
    out = {}
    for g, ms in groups.items():
        out[g] = {k: (float(np.mean([m[k] for m in ms])), float(np.std([m[k] for m in ms])), len(ms))
                  for k in ms[0] if all(m[k] is not None for m in ms)}
    return out


def table(res: dict, key: str | None = None) -> list[str]:
    s = summarise(res, key)
    cols = list(next(iter(s.values())))
    lines = ["| labels | init | " + " | ".join(cols) + " | seeds |", "|---|---|" + "---|" * len(cols) + "---|"]
    for (frac, init), m in sorted(s.items(), key=lambda kv: (kv[0][0], kv[0][1] != "pretrained")):
        lines.append(f"| {frac:g} | {init} | " + " | ".join(f"{m[c][0]:.4f} ± {m[c][1]:.4f}" for c in cols) +
                     f" | {m[cols[0]][2]} |")
    return lines


def verdicts(res: dict, key: str | None = None, metric: str | None = None) -> list[str]:
    """Per fraction: does pre-training help, i.e. is the pre-trained mean ``metric`` above scratch's by
    more than the two standard deviations added (non-overlapping +-1 std intervals)?"""
    s = summarise(res, key)
    metric = metric or HEADLINE[_task(res)][0]
    lines = []
    for frac in sorted({f for f, _ in s}):
        p, c = s.get((frac, "pretrained")), s.get((frac, "scratch"))
        if not p or not c or metric not in p or metric not in c:
            continue
        d = p[metric][0] - c[metric][0]
        sep = abs(d) > p[metric][1] + c[metric][1]
        word = ("helps" if d > 0 else "hurts") if sep else "no separable difference"
        if min(p[metric][2], c[metric][2]) < 2:
            word = "one seed: no verdict"
        lines.append(f"- {frac:g} of the labels: pre-trained {p[metric][0]:.4f} vs scratch {c[metric][0]:.4f} {metric} "
                     f"(difference {d:+.4f}; std {p[metric][1]:.4f} / {c[metric][1]:.4f}) -> **{word}**")
    return lines


def plot(res: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task = _task(res)
    key, what = VIEWS[task][0]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
    s = summarise(res, key)
    for ax, metric in zip(axes, HEADLINE[task]):
        for init, style in (("pretrained", "o-"), ("scratch", "s--")):
            fr = sorted(f for f, i in s if i == init)
            ax.errorbar(fr, [s[(f, init)][metric][0] for f in fr], yerr=[s[(f, init)][metric][1] for f in fr],
                        fmt=style, capsize=3, label=f"{init} encoder")
        ax.set_xscale("log")
        ax.set_xticks(sorted({f for f, _ in s}))
        ax.set_xticklabels([f"{f:g}" for f in sorted({f for f, _ in s})])
        ax.set_xlabel("fraction of labelled train scenes")
        ax.set_ylabel(f"{metric} (mean ± std over seeds)")
        ax.set_title(f"val {metric}, {what.split(' (')[0]}", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)


def write_report(res: dict, path: Path) -> None:
    o = res["options"]
    task = _task(res)
    sched = (f"{o['epochs']} epochs over each fraction's scenes (same epochs for every fraction)"
             if o["schedule"] == "epochs" else f"{o['steps']} steps for every fraction")
    png = f"{HEADLINE[task][0].lower()}_vs_labels.png"
    what = {"detection": "detection", "occupancy": "semantic occupancy (Occ3D format)",
            "map": "BEV map segmentation (nuScenes map expansion)"}[task]
    lines = [f"# Data efficiency: {what} fine-tuning from the pre-trained encoder vs from scratch", "",
             f"Machine: {res['machine']}. World: v1.0-trainval synthetic, {o['scenes']} scenes x {o['seconds']} s at "
             f"{o['width']}x{o['height']}, all ten detection classes; val scenes = the devkit's val split.",
             f"Pre-training: cpu-tiny, {o['pretrain_steps']} steps on every train scene (no labels); rendered depth "
             f"AbsRel on val (LiDAR) {res['depth']['pretrained']:.4f} vs {res['depth']['untrained']:.4f} untrained.",
             f"Fine-tuning: {sched}; seeds {list(o['seeds'])}; overrides {list(o['finetune_overrides'])}.",
             f"Time: data {res['timing_s']['data_s']:.0f} s, pre-training {res['timing_s']['pretrain_s']:.0f} s, "
             f"fine-tuning + evaluation {res['timing_s']['finetune_s']:.0f} s.", "",
             f"## {' and '.join(HEADLINE[task])} vs label fraction", "", f"![{HEADLINE[task][0]} vs labels]({png})", ""]
    for key, label in VIEWS[task]:
        lines += [f"## Val metrics, {label}", "", *table(res, key), ""]
        for metric in HEADLINE[task]:
            lines += verdicts(res, key, metric)
        lines.append("")
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())
