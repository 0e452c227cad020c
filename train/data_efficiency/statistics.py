"""Means over seeds, the report's tables and the verdict per label fraction."""

from __future__ import annotations

import numpy as np

from ..tasks import get_task
from .options import arm_label, arm_order
from .paired import CONFIDENCE, frames_too_few, paired_difference, verdict


def task_of(res: dict) -> str:
    return res.get("options", {}).get("task", "detection")


def summarise(res: dict, key: str | None = None) -> dict:
    """{(fraction, init): {metric: (mean, std, n)}} over seeds, of result view ``key`` (default the first)."""
    task = get_task(task_of(res))
    key = key or task.result_keys[0][0]
    groups = {}
    for r in res["runs"]:
        groups.setdefault((r["fraction"], r["init"]), []).append(task.table_columns(r[key]))
    out = {}
    for g, ms in groups.items():
        out[g] = {k: (float(np.mean([m[k] for m in ms])), float(np.std([m[k] for m in ms])), len(ms))
                  for k in ms[0] if all(m[k] is not None for m in ms)}
    return out


def _in_order(groups: dict):
    """(fraction, init) groups by fraction, then in the arms' order."""
    return sorted(groups.items(), key=lambda kv: (kv[0][0], arm_order(kv[0][1])))


def table(res: dict, key: str | None = None) -> list[str]:
    s = summarise(res, key)
    cols = list(next(iter(s.values())))
    lines = ["| labels | init | " + " | ".join(cols) + " | seeds |", "|---|---|" + "---|" * len(cols) + "---|"]
    for (frac, init), m in _in_order(s):
        lines.append(f"| {frac:g} | {arm_label(init)} | " + " | ".join(f"{m[c][0]:.4f} ± {m[c][1]:.4f}" for c in cols) +
                     f" | {m[cols[0]][2]} |")
    return lines


def comparisons(res: dict) -> list[tuple[str, str]]:
    """(arm, base) pairs judged: every pre-trained arm against scratch, then gs against volume (the paper's
    comparison of renderers)."""
    inits = sorted({r["init"] for r in res["runs"]}, key=arm_order)
    pairs = [(i, "scratch") for i in inits if i != "scratch"] if "scratch" in inits else []
    return pairs + ([("pretrained", "volume")] if {"pretrained", "volume"} <= set(inits) else [])


def paired_line(res: dict, key: str, metric: str, frac: float, a: str, b: str, cache: dict) -> str | None:
    """One comparison's sentence: both means, the paired difference, its interval and what it rests on, the verdict
    (:mod:`.paired`), and a warning when the val frames alone cannot separate the arms' spread."""
    s = summarise(res, key)
    p, c = s.get((frac, a)), s.get((frac, b))
    if not p or not c or metric not in p or metric not in c:
        return None
    d = paired_difference(res, key, metric, frac, a, b, cache=cache)
    if d is None:
        return None
    if b == "scratch":
        word = verdict(d)
    else:
        name = lambda i: arm_label(i).split(" (")[0]
        word = verdict(d, f"{name(a)} is better", f"{name(b)} is better")
    rests = (f"{d['frames']} val frames and {d['seeds']} seeds" if d["by"] == "frames and seeds" else
             f"{d['seeds']} seeds (not re-scored by frame)")
    line = (f"- {frac:g} of the labels: {arm_label(a)} {p[metric][0]:.4f} vs {arm_label(b)} {c[metric][0]:.4f} "
            f"{metric}; paired difference {d['diff']:+.4f}, {CONFIDENCE:.0%} interval [{d['low']:+.4f}, "
            f"{d['high']:+.4f}] over {rests} -> **{word}**")
    if frames_too_few(d, p[metric][1] + c[metric][1]):
        line += (f" (warning: the {d['frames']} val frames alone give [{d['frames_low']:+.4f}, "
                 f"{d['frames_high']:+.4f}], wider than the seeds' spread: too few to separate the arms)")
    return line


def verdicts(res: dict, key: str | None = None, metric: str | None = None, cache: dict | None = None) -> list[str]:
    """Per fraction and comparison (:func:`comparisons`): the paired difference of ``metric`` for the same seed
    and label subset with its bootstrap interval over val frames and seeds, and the verdict it gives
    (:mod:`.paired`); ``cache``: the re-scored draws, shared by the calls of one report."""
    task = get_task(task_of(res))
    key = key or task.result_keys[0][0]
    metric = metric or task.headline[0]
    cache = {} if cache is None else cache
    lines = []
    for frac in sorted({r["fraction"] for r in res["runs"]}):
        for a, b in comparisons(res):
            line = paired_line(res, key, metric, frac, a, b, cache)
            if line:
                lines.append(line)
    return lines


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
    lines = ["| labels | init | " + " | ".join(present) + f" | {last_col} |",
             "|---|---|" + "---|" * (len(present) + 1)]
    for (frac, init), ms in _in_order(groups):
        vals = [f"{np.mean([m[per][c] for m in ms]):.3f}" for c in present]
        last = (f"{np.mean([m['geometry_iou'] for m in ms]):.3f}" if occupancy
                else f"{np.mean([m['tp_errors']['orient_err'] for m in ms]):.2f}")
        lines.append(f"| {frac:g} | {arm_label(init)} | " + " | ".join(vals) + f" | {last} |")
    return lines
