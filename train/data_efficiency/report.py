"""OUT/report.md: the protocol, the time, the figures, the tables and verdicts of every result view."""

from __future__ import annotations

from pathlib import Path

from visionpad.io_utils import atomic_write_bytes

from ..tasks import get_task
from .convergence import CONVERGED_SHARE
from .options import arm_label, arm_order
from .statistics import class_table, table, task_of, verdicts
from .unlabelled_report import unlabelled_section


PAIRED_RULE = ("Verdicts: per label fraction, the pre-trained arm minus scratch for the same seed (the same label "
               "subset and head initialisation), with a 95 % bootstrap interval that resamples the val key frames and "
               "the seeds (1,000 draws; a metric that cannot be re-scored by frame, such as NDS, over the seeds "
               "alone): helps above 0, hurts below, otherwise no separable difference.")


def schedule_sentence(res: dict) -> str:
    o, task = res["options"], get_task(task_of(res))
    if o["schedule"] == "epochs":
        return (f"{o['epochs']} epochs over each fraction's scenes (same epochs for every fraction; this measures how "
                "fast an initialisation fits at a short budget, not the accuracy it ends at)")
    if o["schedule"] == "steps":
        return f"{o['steps']} steps for every fraction"
    conv = [r for r in res["runs"] if r.get("converged") is not None]
    metric = task.validator.metric
    return (f"to convergence: up to {o['converge_steps']} steps (cosine over them), validated every "
            f"{o['converge_eval_every']} steps on {o['holdout_scenes']} train scenes held out of every fine-tune "
            f"({', '.join(conv[0]['holdout']) if conv else '?'}"
            + (f", {conv[0]['holdout_frames']} key frames" if conv and conv[0].get("holdout_frames") else "")
            + "; never trained on, not in the val split), stopped "
            f"after {o['converge_patience']} validations without a better {metric}; the checkpoint with the best "
            f"held-out {metric} is the one scored on val (this measures the accuracy an initialisation ends at). "
            f"Converged (held-out {metric} within {task.converged_tol} over the last {CONVERGED_SHARE:.0%} of a "
            f"run's steps): {sum(r['converged'] for r in conv)} of {len(conv)} runs; chosen steps per run: "
            + ", ".join(f"{r['fraction']:g}/{r['init']}/s{r['seed']}: {r['best_step']} of {r['steps']}" for r in conv))


def _data_lines(res: dict) -> list[str]:
    """What the experiment ran on: the synthetic world, or the user's shard folder and the arms they named."""
    o, d = res["options"], res.get("data")
    frames = {get_task(task_of(res)).frames_of(r[get_task(task_of(res)).result_keys[0][0]]) for r in res["runs"]}
    split = (d or {}).get("eval_split") or o.get("eval_split") or "val"
    scored = f"; {max(frames)} key frames scored on {split}" if frames and max(frames) else ""
    if not d:
        return [f"Machine: {res['machine']}. World: v1.0-trainval synthetic, {o['scenes']} scenes x {o['seconds']} s at "
                f"{o['width']}x{o['height']}, all ten detection classes; val scenes = the devkit's val split{scored}."]
    arms = "; ".join(f"{n} = {src}" for n, src in d["arms"].items()) or "none named"
    train = o["train_split"] or "the shards' train split"
    return [f"Machine: {res['machine']}. Data: the shard folder {d['shards']} (index fingerprint {d['fingerprint']}, "
            f"{d['version']}, {d['scenes']} scenes, {d['keyframes']} key frames); label fractions of split "
            f"{train}{scored}. Named arms: {arms}."]


def _header(res: dict, png: str) -> list[str]:
    o, task, depth, t = res["options"], get_task(task_of(res)), res["depth"], res["timing_s"]
    volume = (f"; volume arm {depth['pretrained_volume']:.4f} vs {depth['untrained_volume']:.4f} untrained."
              if "pretrained_volume" in depth else ".")
    pre = ([f"Pre-training: {o.get('pretrain_preset', 'cpu-tiny')}, recipe {o.get('pretrain_recipe', 'measured')}, "
            f"{o['pretrain_steps']} steps on every train scene (no labels); rendered depth AbsRel (LiDAR) "
            f"{depth['pretrained']:.4f} vs {depth['untrained']:.4f} untrained" + volume]
           if "gs" in o.get("arms", ()) or "volume" in o.get("arms", ()) else [])
    inits = sorted({r["init"] for r in res["runs"]}, key=arm_order)
    return [f"# Data efficiency: {task.title} fine-tuning from pre-trained encoders vs from scratch", "",
            *_data_lines(res), *pre,
            f"Arms: {', '.join(arm_label(i) for i in inits)}.",
            f"Fine-tuning: {schedule_sentence(res)}; seeds {list(o['seeds'])}; overrides {list(o['finetune_overrides'])}.",
            f"Time: data {t['data_s']:.0f} s, pre-training {t['pretrain_s']:.0f} s, fine-tuning + evaluation "
            f"{t['finetune_s']:.0f} s (this invocation; finished pieces are kept, not re-run). Fine-tune training summed "
            f"over the runs as they ran: {sum(r.get('train_s', 0.0) for r in res['runs']):.0f} s wall"
            + (f", {sum(r['cpu_s'] for r in res['runs']):.0f} CPU s" if all(r.get('cpu_s') for r in res['runs']) else "")
            + ".", "",
            f"## {' and '.join(task.headline)} vs label fraction", "", f"![{task.headline[0]} vs labels]({png})", ""]


def write_report(res: dict, path: Path, png: str) -> None:
    task = get_task(task_of(res))
    lines = _header(res, png)
    if res["options"]["schedule"] == "converge":
        lines += ["## Held-out validation curves", "", "![validation curves](validation_curves.png)", ""]
    cache: dict = {}
    for key, label in task.result_keys:
        lines += [f"## Val metrics, {label}", "", *table(res, key), "", PAIRED_RULE, ""]
        for metric in task.headline:
            lines += verdicts(res, key, metric, cache)
        lines.append("")
        if task.class_table:
            what = "AP" if task.class_table == "ap_per_class" else "IoU"
            lines += [f"Per-class {what} ({label.split(' (')[0]}; mean over seeds; classes with ground truth):", "",
                      *class_table(res, key), ""]
    suffix = "_converge" if res["options"]["schedule"] == "converge" else ""
    lines += unlabelled_section(res, f"{task.headline[0].lower()}_vs_pretrain_scenes{suffix}.png")
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())
