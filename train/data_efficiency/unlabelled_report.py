"""The report's section on unlabelled pre-training data: the downstream metric against the pre-training world's
scenes (budget rule) and, at fixed data, against its steps; each point's verdict against scratch; what each world
and pre-training cost; the diagnostics that tell a flat curve's cause (pre-training losses, rendered depth)."""

from __future__ import annotations

from ..tasks import get_task
from .paired import paired_difference, verdict
from .statistics import summarise, task_of


def size_axis(res: dict) -> list[dict]:
    return sorted((r for r in res.get("unlabelled", []) if r["size_axis"]), key=lambda r: r["scenes"])


def budget_axis(res: dict) -> list[dict]:
    return sorted((r for r in res.get("unlabelled", []) if r["budget_axis"]), key=lambda r: r["steps"])


def _points(res: dict, recs: list[dict], key: str, metric: str, column, cache: dict) -> list[str]:
    """A table: one row per label fraction, scratch then each pre-training run (mean ± std, the paired verdict
    against scratch, :mod:`.paired`)."""
    s = summarise(res, key)
    lines = ["| labels | scratch | " + " | ".join(column(r) for r in recs) + " |", "|---|---|" + "---|" * len(recs)]
    for frac in sorted({f for f, _ in s}):
        c = s.get((frac, "scratch"), {}).get(metric)
        row = [f"{c[0]:.4f} ± {c[1]:.4f}" if c else "-"]
        for r in recs:
            p = s.get((frac, r["init"]), {}).get(metric)
            if not p:
                row.append("-")
                continue
            d = paired_difference(res, key, metric, frac, r["init"], cache=cache) if c else None
            word = "" if d is None else f" ({verdict(d)}; {d['diff']:+.4f} [{d['low']:+.4f}, {d['high']:+.4f}])"
            row.append(f"{p[0]:.4f} ± {p[1]:.4f}{word}")
        lines.append(f"| {frac:g} | " + " | ".join(row) + " |")
    return lines


def _costs(recs: list[dict]) -> list[str]:
    lines = ["| pre-training world | steps | pre-training h (wall) | pre-training CPU h | synth s | prep s | images "
             "| shards MB | loader start-up s "
             "| names / tokens shared with the labelled world (tokens checked) | logged terms (mean of the last 10 % of steps) "
             "| rendered depth AbsRel, labelled val |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in recs:
        w, d = r["world"], r["world"]["disjoint"]
        synth = f"{w['synth_s']:.0f}" if w.get("synth_s") is not None else "-"
        prep = f"{w['prep_s']:.0f}" if w.get("prep_s") is not None else "-"
        losses = ", ".join(f"{k} {v:.4f}" for k, v in r["losses"].items())
        cpu = r.get("pretrain_cpu_s", float("nan")) / 3600
        lines.append(f"| {r['scenes']} scenes | {r['steps']} | {r['pretrain_s'] / 3600:.2f} | "
                     f"{'-' if cpu != cpu else f'{cpu:.2f}'} | {synth} | {prep} | "
                     f"{w['images']} | {w['shard_mb']:.0f} | {w['startup_s']:.2f} | {d['names_shared']} / "
                     f"{d['tokens_shared']} ({d['tokens_checked']}) | {losses} | {r['depth_abs_rel']:.4f} |")
    return lines


def unlabelled_section(res: dict, png: str) -> list[str]:
    """The markdown lines of the section (empty without unlabelled arms)."""
    recs = res.get("unlabelled", [])
    if not recs:
        return []
    task, o = get_task(task_of(res)), res["options"]
    key, label = task.result_keys[0]
    rate = (f"{o['pretrain_steps_per_scene']:g} steps a scene" if o.get("pretrain_steps_per_scene") else
            f"the labelled world's own rate ({o['pretrain_steps']} steps over its train scenes)")
    lines = ["## Pre-training on unlabelled scenes", "",
             f"Each pre-training world is the labelled world's generator (seed {o['world_seed']}, {o['seconds']} s scenes "
             f"at {o['width']}x{o['height']}) with its scenes after the labelled world's {o['scenes']}: no labelled or "
             "val scene, name or token is in any of them (checked on the tables, below). Budget rule: steps = scenes x "
             f"{rate}. Fine-tunes as above, on the labelled world; scratch is the same runs as the scratch arm. Each "
             "point: mean ± std over seeds, then its verdict against scratch from the paired difference (same seed "
             "and label subset) and its 95 % bootstrap interval over val frames and seeds.", ""]
    size, budget, cache = size_axis(res), budget_axis(res), {}
    for metric in task.headline:
        if size:
            lines += [f"{metric} ({label}) against the pre-training world's scenes:", "",
                      *_points(res, size, key, metric, lambda r: f"{r['scenes']} scenes, {r['steps']} steps", cache), ""]
        if budget:
            lines += [f"{metric} ({label}) against pre-training steps, {budget[0]['scenes']}-scene world:", "",
                      *_points(res, budget, key, metric, lambda r: f"{r['steps']} steps", cache), ""]
    if size:
        lines += [f"![{task.headline[0]} vs unlabelled pre-training scenes]({png})", ""]
    untrained = res.get("depth", {}).get("untrained")
    ref = f" (the untrained model: {untrained:.4f})" if isinstance(untrained, float) and untrained == untrained else ""
    lines += [f"What each pre-training cost and learned; rendered depth against LiDAR on the labelled world's val "
              f"scenes{ref}:", "", *_costs(recs), ""]
    return lines
