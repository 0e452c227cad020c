"""The report's figures: the headline metrics against the label fraction, and (schedule=converge) the held-out
validation curve of every run."""

from __future__ import annotations

from pathlib import Path

from ..tasks import get_task
from .options import arm_label, arm_order
from .statistics import summarise, task_of

DODGE = 0.04  # log-x offset between label fractions' points at one world size (4 % of x: visible, not misread)
STYLE = {"pretrained": ("o-", "tab:blue"), "volume": ("^-.", "tab:green"), "scratch": ("s--", "tab:orange")}
OTHER_FORMATS = ("D-", "v-", "P-", "X-", "*-")  # a user's or an unlabelled arm: matplotlib's next colour


def _figure(panels: int, size: tuple[float, float]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, panels, figsize=(size[0] * panels, size[1]), dpi=110, squeeze=False)
    return plt, fig, axes[0]


def _finish(plt, fig, axes, png: Path) -> None:
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)


def plot(res: dict, png: Path) -> None:
    task = get_task(task_of(res))
    key, what = task.result_keys[0]
    s = summarise(res, key)
    fractions = sorted({f for f, _ in s})
    plt, fig, axes = _figure(len(task.headline), (5.0, 3.8))
    inits = sorted({i for _, i in s}, key=arm_order)
    for ax, metric in zip(axes, task.headline):
        for n, init in enumerate(inits):
            fmt = STYLE.get(init, (OTHER_FORMATS[n % len(OTHER_FORMATS)], None))[0]
            fr = sorted(f for f, i in s if i == init and metric in s[(f, i)])
            if fr:
                ax.errorbar(fr, [s[(f, init)][metric][0] for f in fr], yerr=[s[(f, init)][metric][1] for f in fr],
                            fmt=fmt, capsize=3, label=arm_label(init))
        ax.set_xscale("log")
        ax.set_xticks(fractions)
        ax.set_xticklabels([f"{f:g}" for f in fractions])
        ax.set_xlabel("fraction of labelled train scenes")
        ax.set_ylabel(f"{metric} (mean ± std over seeds)")
        ax.set_title(f"val {metric}, {what.split(' (')[0]}", fontsize=8)
    _finish(plt, fig, axes, png)


def plot_curves(res: dict, png: Path) -> None:
    """schedule=converge: the held-out validation curve of every run, one panel per label fraction."""
    metric = get_task(task_of(res)).validator.metric
    fracs = sorted({r["fraction"] for r in res["runs"]})
    plt, fig, axes = _figure(len(fracs), (3.6, 3.4))
    for ax, f in zip(axes, fracs):
        for r in (r for r in res["runs"] if r["fraction"] == f):
            c, colour = r.get("val_curve") or [], STYLE.get(r["init"], ("", None))[1]
            if c:
                ax.plot([s for s, _ in c], [v for _, v in c], color=colour, alpha=0.8, linewidth=1,
                        label=arm_label(r["init"]) if r["seed"] == min(res["options"]["seeds"]) else None)
                ax.axvline(r["best_step"], color=colour, alpha=0.25, linewidth=0.8)
        ax.set_title(f"{f:g} of the labels", fontsize=9)
        ax.set_xlabel("step (faint: chosen checkpoint)")
        ax.set_ylabel(f"held-out {metric}")
    _finish(plt, fig, axes, png)


def _unlabelled_panel(ax, s: dict, recs: list[dict], metric: str, x_of, colours) -> None:
    """One panel: per label fraction the metric at each pre-training run (x = ``x_of(record)``) with its seed
    spread, scratch as that fraction's dashed line in its seed-spread band."""
    fracs = sorted({f for f, _ in s})
    for i, frac in enumerate(fracs):
        pts = [(x_of(r), s[(frac, r["init"])][metric]) for r in recs if (frac, r["init"]) in s]
        if pts:
            c = colours[i % len(colours)]
            # fractions side by side at one x, so their error bars do not overlap
            dodge = 1 + DODGE * (i - (len(fracs) - 1) / 2)
            ax.errorbar([x * dodge for x, _ in pts], [m[0] for _, m in pts], yerr=[m[1] for _, m in pts], fmt="o-",
                        color=c, capsize=3, label=f"{frac:g} of the labels")
            if (frac, "scratch") in s:
                mean, std = s[(frac, "scratch")][metric][:2]
                ax.axhline(mean, color=c, linestyle="--", linewidth=1, label=f"{frac:g}: scratch (± std band)")
                ax.axhspan(mean - std, mean + std, color=c, alpha=0.12, linewidth=0)
    ax.set_xscale("log")
    ax.minorticks_off()  # a log axis' minor labels (3x10^1 ...) would crowd the ticks


def plot_unlabelled(res: dict, png: Path) -> None:
    """The headline metrics against the scenes of the unlabelled pre-training worlds (budget rule; x labels carry
    each run's steps, the cost that does not depend on the machine's load), and, where the budget axis was run, a
    second row against the pre-training steps at its fixed world."""
    from .unlabelled_report import budget_axis, size_axis

    task = get_task(task_of(res))
    s = summarise(res, task.result_keys[0][0])
    size, budget = size_axis(res), budget_axis(res)
    if not size and not budget:
        return
    rows = [r for r in (size, budget) if r]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(task.headline)
    fig, axes = plt.subplots(len(rows), n, figsize=(5.4 * n, 4.0 * len(rows)), dpi=110, squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for row, recs in zip(axes, rows):
        by_steps = recs is budget
        for ax, metric in zip(row, task.headline):
            _unlabelled_panel(ax, s, recs, metric, (lambda r: r["steps"]) if by_steps else (lambda r: r["scenes"]),
                              colours)
            if by_steps:
                ax.set_xticks([r["steps"] for r in recs])
                ax.set_xticklabels([f"{r['steps']:,}" for r in recs], fontsize=7)
                ax.set_xlabel(f"pre-training steps ({recs[0]['scenes']}-scene world)")
                ax.set_title(f"val {metric} vs pre-training steps at fixed data", fontsize=8)
            else:
                ax.set_xticks([r["scenes"] for r in recs])
                ax.set_xticklabels([f"{r['scenes']}\n{r['steps']:,} steps" for r in recs], fontsize=7)
                ax.set_xlabel("unlabelled pre-training scenes (steps by the budget rule)")
                ax.set_title(f"val {metric} vs unlabelled pre-training data", fontsize=8)
            ax.set_ylabel(f"val {metric} (mean ± std over seeds)")
    _finish(plt, fig, axes.ravel(), png)
