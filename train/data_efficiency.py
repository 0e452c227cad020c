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
from .validation import VALIDATORS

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
    schedule: str = "epochs"          # epochs | steps | converge (SCHEDULES)
    epochs: int = 3                   # schedule=epochs: passes over each fraction's labelled scenes
    steps: int = 150                  # schedule=steps: optimizer steps of every fine-tune
    converge_steps: int = 1500        # schedule=converge: the long fixed budget (cosine over it) ...
    converge_eval_every: int = 100    # ... validated every N steps on the held-out train scenes ...
    converge_patience: int = 5        # ... stopped after this many validations without a better one
    holdout_scenes: int = 2           # schedule=converge: train scenes held out of every fine-tune for selection
    workers: int = 2
    finetune_overrides: tuple = ("bev_rot_deg=10", "bev_flip=true")
    arms: tuple = ("gs", "scratch")   # encoders fine-tuned (ARMS): gs = VisionPAD pre-training (Gaussian
                                      # splatting), volume = the UniPAD-style volume-rendering pre-training
                                      # (decoder=volume, same steps and losses), scratch = no pre-training


SCHEDULES = ("epochs", "steps", "converge")
# converge: a run has converged when the held-out validations of its last CONVERGED_SHARE of steps lie within the
# task's tolerance of each other (the curve has flattened), in its headline metric
CONVERGED_SHARE = 0.2
CONVERGED_TOL = {"detection": 0.02, "occupancy": 0.01, "map": 0.01}


def validation_curve(metrics_path: Path, key: str) -> list:
    """[(step, value)] of the validations logged in a run's metrics.jsonl."""
    rows = [json.loads(line) for line in Path(metrics_path).read_text().splitlines() if line]
    return [(int(r["step"]), float(r[key])) for r in rows if key in r]


def flattened(curve: list, steps: int, tol: float) -> bool:
    """Whether the validations in the last CONVERGED_SHARE of ``steps`` span less than ``tol`` (at least two)."""
    tail = [v for s, v in curve if s >= (1 - CONVERGED_SHARE) * steps]
    return len(tail) >= 2 and max(tail) - min(tail) < tol


def converge_overrides(steps: int, eval_every: int, patience: int, holdout: int) -> list[str]:
    """The fine-tune keys of schedule=converge: a long fixed budget (cosine over it), validated every ``eval_every``
    steps on ``holdout`` train scenes held out of the fine-tune (best.pt chosen on them), early stopping."""
    return [f"max_steps={steps}", f"schedule_steps={steps}", f"eval_every={eval_every}", "eval_split=holdout",
            f"holdout_scenes={holdout}", f"early_stop_patience={patience}"]


def converge_record(task: str, cfg, shards: str, run_dir: Path, summary: dict) -> dict:
    """What a converged run reports beside its val metrics: the held-out curve, the chosen step (best.pt), whether
    it stopped early and whether its curve flattened (CONVERGED_TOL), and the held-out scenes."""
    curve = validation_curve(Path(run_dir) / "metrics.jsonl", VALIDATORS[task].metric)
    best = load_checkpoint(Path(run_dir) / "checkpoints" / "best.pt")
    return {"best_step": int(best["step"]), "stopped_early": summary["stopped_early"], "val_curve": curve,
            "converged": flattened(curve, summary["steps"], CONVERGED_TOL[task]),
            "holdout": build.holdout_names(cfg, shards)}


# arm -> the ``init`` name its runs carry (gs keeps "pretrained": the runs of earlier experiments stay valid)
ARMS = {"gs": "pretrained", "volume": "volume", "scratch": "scratch"}
ARM_LABEL = {"pretrained": "gs (VisionPAD pre-training)", "volume": "volume (UniPAD-style pre-training)",
             "scratch": "scratch"}


def run_experiment(opt: ExperimentOptions, stage=None) -> dict:
    stage = stage or (lambda s: logger.info("%s", s))
    if opt.task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {opt.task!r}")
    occupancy = opt.task == "occupancy"
    if opt.schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {', '.join(SCHEDULES)}, got {opt.schedule!r}")
    converge = opt.schedule == "converge"
    suffix = "_converge" if converge else ""  # converged runs live beside the short-budget ones (same world, pretrain)
    out = Path(opt.out)
    root, shards = out / "data" / "synth", out / "data" / "shards"
    t0 = time.time()
    sopt = SynthOptions(out=str(root), version="v1.0-trainval", scenes=opt.scenes, seconds=opt.seconds,
                        width=opt.width, height=opt.height, seed=opt.world_seed, supersample=1, all_classes=True,
                        occ_voxel=1.0, occ3d=occupancy, workers=opt.workers)
    if not _synth_done(root, sopt):
        stale = sorted({p for p in (shards, out / "pretrain", out / "finetune", *out.glob("pretrain_*"),
                                    *out.glob("depth_*.json")) if p.exists()})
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
    # -- pre-training once per pre-trained arm, on every train scene, no labels
    t0 = time.time()
    unknown = [a for a in opt.arms if a not in ARMS]
    if unknown or not opt.arms:
        raise ValueError(f"arms must be among {', '.join(ARMS)}, got {', '.join(opt.arms) or 'none'}")
    checkpoints, depth = {}, {}
    for arm in [a for a in opt.arms if a != "scratch"]:
        pcfg = make_config("cpu-tiny", ["train_split=train", f"max_steps={opt.pretrain_steps}",
                                        f"schedule_steps={opt.pretrain_steps}", "seed=0", *DEMO_RECIPE,
                                        *(["decoder=volume"] if arm == "volume" else [])],
                           loss_preset=DEMO_LOSS_PRESET)
        pt_dir = out / ("pretrain" if arm == "gs" else f"pretrain_{arm}")
        pt_last = pt_dir / "checkpoints" / "last.pt"
        if pt_last.exists() and load_checkpoint(pt_last)["step"] >= opt.pretrain_steps:
            stage(f"pretrain ({arm}): finished, kept ({pt_last})")
        else:
            stage(f"pretrain ({arm}): {opt.pretrain_steps} steps on the train scenes")
            # resumes; a folder without last.pt holds only an interrupted start
            run_pretrain(pcfg, str(shards), str(pt_dir), resume=pt_last.exists(), overwrite=True)
        checkpoints[ARMS[arm]] = pt_last
        torch.manual_seed(pcfg.seed)
        untrained = out / ("pretrain_untrained.pt" if arm == "gs" else f"pretrain_{arm}_untrained.pt")
        if not untrained.exists():
            save_checkpoint(untrained, {"model": build.pretrain_model(pcfg).state_dict(), "config": pcfg.to_dict()})
        arm_tag = "" if arm == "gs" else f"_{arm}"
        for k, c in (("untrained", untrained), ("pretrained", pt_last)):
            depth[k + arm_tag] = cached_json(out / f"depth_{k}{arm_tag}.json",
                                            lambda c=c: evaluate(c, str(shards), split="val"))
    timing["pretrain_s"] = time.time() - t0
    # -- fine-tune every (fraction, init, seed)
    t0 = time.time()
    runs = []
    for frac in opt.fractions:
        for init in [ARMS[a] for a in opt.arms]:
            for seed in opt.seeds:
                tag = f"{TAG[opt.task]}_{frac:g}_{init}_s{seed}"
                rd = out / f"finetune{suffix}" / tag
                sched = [f"epochs={opt.epochs}"] if opt.schedule == "epochs" else [f"max_steps={opt.steps}",
                                                                                  f"schedule_steps={opt.steps}"]
                if converge:
                    sched = converge_overrides(opt.converge_steps, opt.converge_eval_every, opt.converge_patience,
                                               opt.holdout_scenes)
                cfg = make_config("cpu-tiny", [*DEMO_RECIPE, f"task={opt.task}",
                                               f"init={checkpoints.get(init, 'scratch')}",
                                               f"subset={frac}", f"seed={seed}", "train_split=train", "preview_every=0",
                                               "log_every=20", *sched, *opt.finetune_overrides])

                def one(cfg=cfg, rd=rd, tag=tag):
                    stage(f"finetune {tag}")
                    t = time.time()
                    s = run_finetune(cfg, str(shards), str(rd), resume=(rd / "checkpoints" / "last.pt").exists(),
                                     overwrite=True)
                    train_s = time.time() - t
                    # converge: the checkpoint the held-out scenes chose; scored on the val split it never saw
                    ck = rd / "checkpoints" / ("best.pt" if converge else "last.pt")
                    r = EVALUATE[opt.task](ck, str(shards), "val", pictures=2)
                    extra = converge_record(opt.task, cfg, str(shards), rd, s) if converge else {}
                    return {"steps": s["steps"], "train_s": train_s, **{k: r[k] for k, _ in VIEWS[opt.task]},
                            "scenes": json.loads((rd / "scenes.json").read_text())["scene_names"], **extra}

                runs.append({"fraction": frac, "init": init, "seed": seed,
                             **cached_json(out / f"finetune{suffix}" / f"{tag}.json", one)})
    timing["finetune_s"] = time.time() - t0
    res = {"options": asdict(opt), "machine": machine_description(), "timing_s": timing, "depth": {
        k: v["depth_lidar"]["metric"]["abs_rel"] for k, v in depth.items()}, "runs": runs}
    if "gs" not in opt.arms:  # the report's depth line names the Gaussian arm's figures
        res["depth"].setdefault("pretrained", float("nan"))
        res["depth"].setdefault("untrained", float("nan"))
    atomic_write_json(out / f"results{suffix}.json", res)
    plot(res, out / f"{HEADLINE[opt.task][0].lower()}_vs_labels{suffix}.png")
    if converge:
        plot_curves(res, out / "validation_curves.png")
    write_report(res, out / f"report{suffix}.md")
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
    order = list(ARM_LABEL)
    for (frac, init), m in sorted(s.items(), key=lambda kv: (kv[0][0], order.index(kv[0][1]))):
        lines.append(f"| {frac:g} | {ARM_LABEL[init]} | " + " | ".join(f"{m[c][0]:.4f} ± {m[c][1]:.4f}" for c in cols) +
                     f" | {m[cols[0]][2]} |")
    return lines


def verdicts(res: dict, key: str | None = None, metric: str | None = None) -> list[str]:
    """Per fraction and pre-trained arm: does pre-training help, i.e. is the arm's mean ``metric`` above scratch's
    by more than the two standard deviations added (non-overlapping +-1 std intervals)? With both pre-trained arms,
    the same test between them (the paper's comparison of renderers)."""
    s = summarise(res, key)
    metric = metric or HEADLINE[_task(res)][0]
    lines = []
    pairs = [("pretrained", "scratch"), ("volume", "scratch"), ("pretrained", "volume")]
    for frac in sorted({f for f, _ in s}):
        for a, b in pairs:
            p, c = s.get((frac, a)), s.get((frac, b))
            if not p or not c or metric not in p or metric not in c:
                continue
            d = p[metric][0] - c[metric][0]
            sep = abs(d) > p[metric][1] + c[metric][1]
            if b == "scratch":
                word = ("helps" if d > 0 else "hurts") if sep else "no separable difference"
            else:
                word = (f"{a if d > 0 else b} is better" if sep else "no separable difference").replace(
                    "pretrained", "gs")
            if min(p[metric][2], c[metric][2]) < 2:
                word = "one seed: no verdict"
            lines.append(f"- {frac:g} of the labels: {ARM_LABEL[a]} {p[metric][0]:.4f} vs {ARM_LABEL[b]} "
                         f"{c[metric][0]:.4f} {metric} (difference {d:+.4f}; std {p[metric][1]:.4f} / "
                         f"{c[metric][1]:.4f}) -> **{word}**")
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
        for init, style in (("pretrained", "o-"), ("volume", "^-."), ("scratch", "s--")):
            fr = sorted(f for f, i in s if i == init)
            if not fr:
                continue
            ax.errorbar(fr, [s[(f, init)][metric][0] for f in fr], yerr=[s[(f, init)][metric][1] for f in fr],
                        fmt=style, capsize=3, label=ARM_LABEL[init])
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


def plot_curves(res: dict, png: Path) -> None:
    """schedule=converge: the held-out validation curve of every run, one panel per label fraction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task = _task(res)
    metric = VALIDATORS[task].metric
    fracs = sorted({r["fraction"] for r in res["runs"]})
    fig, axes = plt.subplots(1, len(fracs), figsize=(3.6 * len(fracs), 3.4), dpi=110, squeeze=False)
    colours = {"pretrained": "tab:blue", "volume": "tab:green", "scratch": "tab:orange"}
    for ax, f in zip(axes[0], fracs):
        for r in (r for r in res["runs"] if r["fraction"] == f):
            c = r.get("val_curve") or []
            if c:
                ax.plot([s for s, _ in c], [v for _, v in c], color=colours[r["init"]], alpha=0.8, linewidth=1,
                        label=ARM_LABEL[r["init"]] if r["seed"] == min(res["options"]["seeds"]) else None)
                ax.axvline(r["best_step"], color=colours[r["init"]], alpha=0.25, linewidth=0.8)
        ax.set_title(f"{f:g} of the labels", fontsize=9)
        ax.set_xlabel("step (faint: chosen checkpoint)")
        ax.set_ylabel(f"held-out {metric}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)


def write_report(res: dict, path: Path) -> None:
    o = res["options"]
    task = _task(res)
    sched = (f"{o['epochs']} epochs over each fraction's scenes (same epochs for every fraction; this measures how "
             "fast an initialisation fits at a short budget, not the accuracy it ends at)"
             if o["schedule"] == "epochs" else f"{o['steps']} steps for every fraction")
    if o["schedule"] == "converge":
        conv = [r for r in res["runs"] if r.get("converged") is not None]
        metric = VALIDATORS[task].metric
        sched = (f"to convergence: up to {o['converge_steps']} steps (cosine over them), validated every "
                 f"{o['converge_eval_every']} steps on {o['holdout_scenes']} train scenes held out of every fine-tune "
                 f"({', '.join(conv[0]['holdout']) if conv else '?'}; never trained on, not in the val split), stopped "
                 f"after {o['converge_patience']} validations without a better {metric}; the checkpoint with the best "
                 f"held-out {metric} is the one scored on val (this measures the accuracy an initialisation ends at). "
                 f"Converged (held-out {metric} within {CONVERGED_TOL[task]} over the last {CONVERGED_SHARE:.0%} of a "
                 f"run's steps): {sum(r['converged'] for r in conv)} of {len(conv)} runs; chosen steps per run: "
                 + ", ".join(f"{r['fraction']:g}/{r['init']}/s{r['seed']}: {r['best_step']} of {r['steps']}"
                             for r in conv))
    png = f"{HEADLINE[task][0].lower()}_vs_labels{'_converge' if o['schedule'] == 'converge' else ''}.png"
    what = {"detection": "detection", "occupancy": "semantic occupancy (Occ3D format)",
            "map": "BEV map segmentation (nuScenes map expansion)"}[task]
    lines = [f"# Data efficiency: {what} fine-tuning from pre-trained encoders vs from scratch", "",
             f"Machine: {res['machine']}. World: v1.0-trainval synthetic, {o['scenes']} scenes x {o['seconds']} s at "
             f"{o['width']}x{o['height']}, all ten detection classes; val scenes = the devkit's val split.",
             f"Pre-training: cpu-tiny, {o['pretrain_steps']} steps on every train scene (no labels); rendered depth "
             f"AbsRel on val (LiDAR) {res['depth']['pretrained']:.4f} vs {res['depth']['untrained']:.4f} untrained"
             + (f"; volume arm {res['depth']['pretrained_volume']:.4f} vs {res['depth']['untrained_volume']:.4f} "
                "untrained." if "pretrained_volume" in res["depth"] else "."),
             f"Arms: {', '.join(ARM_LABEL[ARMS[a]] for a in o.get('arms', ('gs', 'scratch')))}.",
             f"Fine-tuning: {sched}; seeds {list(o['seeds'])}; overrides {list(o['finetune_overrides'])}.",
             f"Time: data {res['timing_s']['data_s']:.0f} s, pre-training {res['timing_s']['pretrain_s']:.0f} s, "
             f"fine-tuning + evaluation {res['timing_s']['finetune_s']:.0f} s (this invocation; finished pieces are "
             f"kept, not re-run). Fine-tune training summed over the runs as they ran: "
             f"{sum(r.get('train_s', 0.0) for r in res['runs']):.0f} s.", "",
             f"## {' and '.join(HEADLINE[task])} vs label fraction", "", f"![{HEADLINE[task][0]} vs labels]({png})", ""]
    if o["schedule"] == "converge":
        lines += ["## Held-out validation curves", "", "![validation curves](validation_curves.png)", ""]
    for key, label in VIEWS[task]:
        lines += [f"## Val metrics, {label}", "", *table(res, key), ""]
        for metric in HEADLINE[task]:
            lines += verdicts(res, key, metric)
        lines.append("")
        if task in ("detection", "occupancy"):
            what = "AP" if task == "detection" else "IoU"
            lines += [f"Per-class {what} ({label.split(' (')[0]}; mean over seeds; classes with ground truth):", "",
                      *class_table(res, key), ""]
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())


def class_table(res: dict, key: str) -> list[str]:
    """Per class, mean over seeds per (fraction, arm): detection the devkit's AP and the orientation error (is
    heading learned?); occupancy the Occ3D IoU of every class with ground truth (are objects learned, or only the
    ground?) and the geometry IoU."""
    groups: dict = {}
    for r in res["runs"]:
        m = r[key]
        if "ap_per_class" in m or "iou_per_class" in m:
            groups.setdefault((r["fraction"], r["init"]), []).append(m)
    if not groups:
        return []
    first = next(iter(groups.values()))[0]
    occupancy = "iou_per_class" in first
    if occupancy:  # a class absent from the val ground truth has IoU None: named by the report, not tabled
        per, last_col = "iou_per_class", "IoU_geo"
        present = [c for c, v in first[per].items() if v is not None]
    else:
        per, last_col = "ap_per_class", "mAOE rad"
        present = first.get("classes_present", []) or sorted(first[per])
    order = list(ARM_LABEL)
    lines = ["| labels | init | " + " | ".join(present) + f" | {last_col} |",
             "|---|---|" + "---|" * (len(present) + 1)]
    for (frac, init), ms in sorted(groups.items(), key=lambda kv: (kv[0][0], order.index(kv[0][1]))):
        vals = [f"{np.mean([m[per][c] for m in ms]):.3f}" for c in present]
        last = (f"{np.mean([m['geometry_iou'] for m in ms]):.3f}" if occupancy
                else f"{np.mean([m['tp_errors']['orient_err'] for m in ms]):.2f}")
        lines.append(f"| {frac:g} | {ARM_LABEL[init]} | " + " | ".join(vals) + f" | {last} |")
    return lines
