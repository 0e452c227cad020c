"""The demo's ``report.md``: loss curve, previews, and trained-vs-untrained metrics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from visionpad.io_utils import atomic_write_bytes


LOSS_NAMES = {"total": "total (weighted sum)", "img": "L_img: image L1, current frame",
              "vel": "L_vel: image L1 of the warped volume, adjacent frame", "pc": "L_pc: photometric consistency",
              "smooth": "disparity smoothness", "spatial": "cross-camera photometric", "vel_sparsity": "velocity sparsity",
              "lidar_depth": "LiDAR depth L1 (C+L)"}
COINCIDE_REL = 0.1  # two loss curves "coincide" when their median relative difference is below 10 %


def _smooth(y: np.ndarray, w: int) -> np.ndarray:
    """Trailing mean over up to ``w`` steps, defined from the first step on (the window grows at the start)."""
    c = np.cumsum(np.insert(y, 0, 0.0))
    i = np.arange(1, len(y) + 1)
    lo = np.maximum(0, i - w)
    return (c[i] - c[lo]) / (i - lo)


def plot_losses(metrics_path: Path, png: Path, title: str = "pre-training losses (unweighted terms)",
                val_key: str | None = None) -> None:
    """The logged loss terms against the step; with ``val_key`` (a validation metric in metrics.jsonl) its curve
    in a second panel beside them."""
    import matplotlib

    matplotlib.use("Agg")  # matplotlib comes with nuscenes-devkit; no display needed
    import matplotlib.pyplot as plt

    rows = [json.loads(l) for l in Path(metrics_path).read_text().splitlines() if l]
    steps = np.array([r["step"] for r in rows])
    val = [(r["step"], r[val_key]) for r in rows if val_key and val_key in r]
    if val:
        fig, (ax, vax) = plt.subplots(1, 2, figsize=(13, 3.8), dpi=110, gridspec_kw={"width_ratios": [2, 1]})
        vax.plot([s for s, _ in val], [v for _, v in val], "o-")
        vax.set_xlabel("step")
        vax.set_ylabel(val_key)
        vax.set_title(f"validation: {val_key}", fontsize=10)
        vax.grid(alpha=0.3)
    else:
        fig, ax = plt.subplots(figsize=(9, 3.8), dpi=110)
    w = max(1, len(rows) // 30)
    for k in LOSS_NAMES:
        if k in rows[0]:
            y = np.array([r.get(k, np.nan) for r in rows], float)
            line, = ax.plot(steps, _smooth(y, w), label=LOSS_NAMES[k])
            ax.plot(steps, y, color=line.get_color(), alpha=0.15, linewidth=0.7)
    ax.set_xlabel("step")
    ax.set_ylabel(f"loss (faint: per step; line: mean of the last {w})")
    ax.set_yscale("log")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)


def coinciding_curves(metrics_path: Path, a: str = "img", b: str = "vel") -> float | None:
    """Median relative difference of two logged losses when below COINCIDE_REL (their curves overlap), else None."""
    rows = [json.loads(l) for l in Path(metrics_path).read_text().splitlines() if l]
    if not rows or a not in rows[0] or b not in rows[0]:
        return None
    x, y = np.array([r[a] for r in rows], float), np.array([r[b] for r in rows], float)
    rel = float(np.median(np.abs(x - y) / np.maximum(np.abs(x), 1e-12)))
    return rel if rel < COINCIDE_REL else None


def _row(name, r):
    m = r["depth_exact"]["metric"] if "depth_exact" in r else {}
    st = r.get("depth_exact_static", {}).get("metric", {})
    mv = r.get("depth_exact_moving", {}).get("metric", {})
    l = r["depth_lidar"]["metric"]
    ms = r["depth_lidar"]["median_scaled"]
    v = r.get("velocity", {})
    f = lambda x: "n/a" if x is None else f"{x:.3f}"
    return (f"| {name} | {f(l.get('abs_rel'))} | {f(l.get('rmse'))} | {f(l.get('a1'))} | {f(ms.get('abs_rel'))} | "
            f"{f(m.get('abs_rel'))} | {f(st.get('abs_rel'))} | {f(mv.get('abs_rel'))} | {f(r['image']['psnr'])} | "
            f"{f(v.get('epe_dynamic'))} | {f(v.get('epe_static'))} |")


def velocity_verdict(r: dict) -> list:
    """Is motion learned, i.e. is the EPE on moving voxels below what predicting zero scores? Then the
    same for boxes moving across the ego's heading, where there are any (e.g. ``--cross-traffic``)."""
    v = r.get("velocity") or {}
    epe, zero = v.get("epe_dynamic"), v.get("epe_dynamic_zero_baseline")
    if epe is None or zero is None:
        return []
    verdict = "learned" if epe < zero else "NOT learned"
    static = "" if v.get("epe_static") is None else f" (static voxels: {v['epe_static']:.3f} m/s, 0 is perfect)"
    lines = [f"Motion: EPE on moving voxels {epe:.3f} m/s vs {zero:.3f} for predicting zero velocity -> "
             f"**{verdict}**{static}.", ""]
    if v.get("across_voxels"):
        lines += [f"Voxels of boxes moving across the ego's heading ({v['across_voxels']}): EPE "
                  f"{v['epe_across']:.3f} m/s vs {v['epe_across_zero_baseline']:.3f} for zero velocity.", ""]
    return lines


def coincide_note(metrics_path: Path) -> list:
    rel = coinciding_curves(metrics_path) if Path(metrics_path).exists() else None
    if rel is None:
        return []
    return [f"The L_img and L_vel curves lie on top of each other (median relative difference {100 * rel:.1f} %): "
            "both are the L1 between a render of the volume and a camera image, and the adjacent sweep is only "
            "50-100 ms away, so the two images, and the two renders, are nearly the same. That is expected, not a "
            "logging error.", ""]


def write_report(out: Path, info: dict, untrained: dict, trained: dict) -> Path:
    out = Path(out)
    a0 = untrained["depth_lidar"]["metric"]["abs_rel"]
    a1 = trained["depth_lidar"]["metric"]["abs_rel"]
    ok = a1 <= 0.5 * a0
    previews = sorted((out / "run" / "previews").glob("*.png"))
    lines = [
        "# VisionPAD demo report", "",
        f"Synthetic world: {info['scenes']} scenes x {info['seconds']} s at {info['width']}x{info['height']}, "
        f"seed {info['seed']}; trained on `mini_train` scenes, evaluated on the held-out `mini_val` scenes.",
        f"Pre-training: preset `cpu-tiny`, {info['steps']} steps in {info['train_seconds']:.0f} s of training on this "
        f"machine ({info['machine']})" + (f"; the run was resumed at step {info['resumed_from']} and the time counts "
                                          f"every part" if info.get("resumed_from") is not None else "") + ".",
        "Time per stage in this call: " + ", ".join(
            f"{k} " + ("reused" if v is None else f"{v:.0f} s") for k, v in info.get("stage_seconds", {}).items()) + ".", "",
        "## Held-out depth, image and velocity metrics", "",
        "| model | AbsRel (LiDAR) | RMSE m (LiDAR) | d<1.25 (LiDAR) | AbsRel median-scaled (LiDAR) | AbsRel (exact GT) | "
        "AbsRel exact, static pixels | AbsRel exact, moving pixels | PSNR dB | "
        "velocity EPE moving m/s | velocity EPE static m/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        _row("untrained (same init)", untrained), _row("pre-trained", trained), "",
        f"Target (AbsRel of the trained model at most half the untrained one, LiDAR depth): "
        f"{a1:.3f} vs {a0:.3f} -> **{'met' if ok else 'NOT met'}** (ratio {a1 / a0:.2f}).", "",
        f"Depth range {trained['depth_lidar']['range_m'][0]}-{trained['depth_lidar']['range_m'][1]} m; "
        f"{trained['depth_lidar']['images']} camera images. Moving pixels: the synthetic world's "
        f"per-pixel velocity >= 0.5 m/s (they violate the static-scene assumption of the photometric loss).", "",
        *velocity_verdict(trained),
        "## Loss curve", "", "![loss](loss_curve.png)", "",
        *coincide_note(out / "run" / "metrics.jsonl"),
        "## A held-out sample before and after pre-training", "",
        "The first `mini_val` sample (never trained on), rendered by the untrained model (left) and the pre-trained "
        "one (right). Rows: input view, rendered RGB, rendered depth (colour bar in metres, black where nothing is "
        "rendered), the volume warped to the adjacent sweep and its render, that adjacent frame, and the "
        "photometric residual of reprojecting the adjacent frames through the rendered depth.", "",
        "![held-out before and after](heldout_before_after.png)", "",
        "## Training previews", "", "Training samples at the given steps (same rows).", "",
    ]
    for p in previews[-3:]:
        lines += [f"### {p.stem}", "", f"![{p.stem}](run/previews/{p.name})", ""]
    lines += ["## Full metrics", "", "```json", json.dumps({"untrained": untrained, "trained": trained}, indent=1), "```"]
    path = out / "report.md"
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return path
