"""Means over seeds, the report's tables and the verdict per label fraction."""

from __future__ import annotations

import numpy as np

from ..tasks import get_task
from .options import arm_label, arm_order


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


def _verdict(a: str, b: str, d: float, separable: bool, seeds: int) -> str:
    if seeds < 2:
        return "one seed: no verdict"
    if not separable:
        return "no separable difference"
    if b == "scratch":
        return "helps" if d > 0 else "hurts"
    return f"{a if d > 0 else b} is better".replace("pretrained", "gs")


def verdicts(res: dict, key: str | None = None, metric: str | None = None) -> list[str]:
    """Per fraction and pre-trained arm: does pre-training help, i.e. is the arm's mean ``metric`` above scratch's
    by more than the two standard deviations added (non-overlapping +-1 std intervals)? With both pre-trained arms,
    the same test between them (the paper's comparison of renderers)."""
    s = summarise(res, key)
    metric = metric or get_task(task_of(res)).headline[0]
    lines = []
    for frac in sorted({f for f, _ in s}):
        for a, b in (("pretrained", "scratch"), ("volume", "scratch"), ("pretrained", "volume")):
            p, c = s.get((frac, a)), s.get((frac, b))
            if not p or not c or metric not in p or metric not in c:
                continue
            d = p[metric][0] - c[metric][0]
            word = _verdict(a, b, d, abs(d) > p[metric][1] + c[metric][1], min(p[metric][2], c[metric][2]))
            lines.append(f"- {frac:g} of the labels: {arm_label(a)} {p[metric][0]:.4f} vs {arm_label(b)} "
                         f"{c[metric][0]:.4f} {metric} (difference {d:+.4f}; std {p[metric][1]:.4f} / "
                         f"{c[metric][1]:.4f}) -> **{word}**")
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
