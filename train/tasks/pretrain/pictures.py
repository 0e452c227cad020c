"""Labelled PNG previews of pre-training: one column per camera, one row per stage of the method (input view,
rendered RGB, rendered depth, warped render, adjacent frame, photometric residual), with the row names,
the camera names, a depth colour bar in metres and the residual's scale. ``compare_grids`` puts the
previews of several models on the same (held-out) sample side by side."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from visionpad.io_utils import write_png
from visionpad.render import covered_depth

PREVIEW_MAX_DEPTH_M = 40.0
PREVIEW_MAX_RESIDUAL = 0.3   # photometric error (SSIM/L1 mix, per pixel) drawn at full colour
PREVIEW_MIN_ALPHA = 0.05     # pixels with less rendered alpha show no depth (black): nothing was rendered there
TILE_SCALE = 2               # tiles are drawn at twice the render size
LABEL_W, HEADER_H, BAR_H = 168, 20, 34
FONT = cv2.FONT_HERSHEY_SIMPLEX
WHITE = (255, 255, 255)


def _rgb(t: torch.Tensor) -> np.ndarray:  # [3,H,W] in [0,1] -> BGR uint8
    return (t.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy()[..., ::-1] * 255).astype(np.uint8)


def _depth_colours(x: np.ndarray) -> np.ndarray:  # x in [0, 1] of PREVIEW_MAX_DEPTH_M: near red, far blue
    return cv2.applyColorMap(((1 - x.clip(0, 1)) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)


def _depth(d: torch.Tensor, alpha: torch.Tensor) -> np.ndarray:  # [1,H,W] metres, [1,H,W]
    d = covered_depth(d.detach().float()[0], alpha.detach().float()[0], PREVIEW_MIN_ALPHA).cpu().numpy()
    img = _depth_colours(d / PREVIEW_MAX_DEPTH_M)
    img[d == 0] = 0
    return img


def _residual_colours(x: np.ndarray) -> np.ndarray:
    return cv2.applyColorMap((x.clip(0, 1) * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)


def _residual(e: torch.Tensor) -> np.ndarray:
    return _residual_colours(e.detach().float()[0].cpu().numpy() / PREVIEW_MAX_RESIDUAL)


def _text(img, s, org, scale=0.45):
    cv2.putText(img, s, org, FONT, scale, WHITE, 1, cv2.LINE_AA)


def _colour_bar(width: int, colours, ticks, label: str) -> np.ndarray:
    bar = np.zeros((BAR_H, width, 3), np.uint8)
    x0, x1 = LABEL_W, width - 10
    ramp = colours(np.linspace(0, 1, x1 - x0)[None])
    bar[4:14, x0:x1] = np.repeat(ramp, 10, 0)
    _text(bar, label, (4, 14))
    for frac, name in ticks:
        x = int(x0 + frac * (x1 - x0 - 1))
        cv2.line(bar, (x, 14), (x, 18), WHITE, 1)
        _text(bar, name, (max(0, x - 8), 30), 0.38)
    return bar


def preview_rows(out: dict, cfg, b: int = 0) -> list[tuple[str, list[np.ndarray]]]:
    """(row name, one BGR tile per camera) of batch element ``b``."""
    V = out["color"].shape[1]
    rows = [("input view", [_rgb(out["target"][b, v]) for v in range(V)]),
            ("rendered RGB", [_rgb(out["color"][b, v]) for v in range(V)]),
            ("rendered depth", [_depth(out["expected_depth"][b, v], out["alpha"][b, v]) for v in range(V)])]
    if "warped_color" in out:
        rows.append((f"warped render ({cfg.warp_offset:+d})", [_rgb(out["warped_color"][b, v]) for v in range(V)]))
        rows.append((f"adjacent frame ({cfg.warp_offset:+d})",
                     [_rgb(out["adjacent"][cfg.warp_offset]["images"][b, v]) for v in range(V)]))
    if "pc_error" in out:
        rows.append(("photometric residual", [_residual(out["pc_error"][b, v]) for v in range(V)]))
    return rows


def preview_grid(batch: dict, out: dict, cfg, channels=None, title: str = "") -> np.ndarray:
    """BGR: a title band, camera names, the labelled rows, then the depth and residual scales."""
    rows = preview_rows(out, cfg)
    V = len(rows[0][1])
    channels = channels or [f"camera {v}" for v in range(V)]
    th, tw = rows[0][1][0].shape[:2]
    th, tw = th * TILE_SCALE, tw * TILE_SCALE
    width = LABEL_W + V * tw
    header = np.zeros((HEADER_H * 2, width, 3), np.uint8)
    _text(header, title, (4, 14))
    for v, name in enumerate(channels):
        _text(header, name, (LABEL_W + v * tw + 4, HEADER_H + 14), 0.4)
    parts = [header]
    for name, tiles in rows:
        row = np.zeros((th, width, 3), np.uint8)
        _text(row, name, (4, th // 2 + 5))
        for v, t in enumerate(tiles):
            row[:, LABEL_W + v * tw:LABEL_W + (v + 1) * tw] = cv2.resize(t, (tw, th), interpolation=cv2.INTER_NEAREST)
        parts.append(row)
    m = PREVIEW_MAX_DEPTH_M
    parts.append(_colour_bar(width, _depth_colours, [(i / 4, f"{m * i / 4:.0f} m") for i in range(5)],
                             "depth (black: none)"))
    if any(name == "photometric residual" for name, _ in rows):
        parts.append(_colour_bar(width, _residual_colours, [(i / 3, f"{PREVIEW_MAX_RESIDUAL * i / 3:.1f}") for i in range(4)],
                                 "residual (SSIM/L1)"))
    return np.concatenate(parts, 0)


def compare_grids(grids: list[np.ndarray]) -> np.ndarray:
    """Previews side by side (same height), with a gap."""
    h = max(g.shape[0] for g in grids)
    padded = [np.pad(g, ((0, h - g.shape[0]), (0, 8), (0, 0))) for g in grids]
    return np.concatenate(padded, 1)


def write_preview(path: Path, batch: dict, out: dict, cfg) -> None:
    """A training step's preview (batch element 0: a training sample)."""
    chans = batch["channel"][0] if "channel" in batch else None
    write_png(path, preview_grid(batch, out, cfg, chans, f"training sample, step {Path(path).stem[4:].lstrip('0') or 0}"))
