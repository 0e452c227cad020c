"""PNG preview grids of a training step (written into the run folder)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

PREVIEW_MAX_DEPTH_M = 40.0


def _rgb(t: torch.Tensor) -> np.ndarray:  # [3,H,W] in [0,1] -> BGR uint8
    return (t.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy()[..., ::-1] * 255).astype(np.uint8)


def _depth(d: torch.Tensor, max_depth=PREVIEW_MAX_DEPTH_M) -> np.ndarray:  # [1,H,W] metres
    x = (d.detach().float()[0].cpu().numpy() / max_depth).clip(0, 1)
    return cv2.applyColorMap(((1 - x) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)


def _gray(e: torch.Tensor) -> np.ndarray:
    x = (e.detach().float()[0].cpu().numpy() / 0.3).clip(0, 1)
    return cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)


def preview_grid(batch: dict, out: dict, cfg) -> np.ndarray:
    """Rows: input views, rendered RGB, rendered depth, warped render, adjacent frame, photometric residual."""
    b = 0
    V = out["color"].shape[1]
    rows = [[_rgb(out["target"][b, v]) for v in range(V)], [_rgb(out["color"][b, v]) for v in range(V)],
            [_depth(out["expected_depth"][b, v] * (out["alpha"][b, v] > 0.05)) for v in range(V)]]
    if "warped_color" in out:
        rows.append([_rgb(out["warped_color"][b, v]) for v in range(V)])
        rows.append([_rgb(out["adjacent"][cfg.warp_offset]["images"][b, v]) for v in range(V)])
    if "pc_error" in out:
        rows.append([_gray(out["pc_error"][b, v]) for v in range(V)])
    return np.concatenate([np.concatenate(r, 1) for r in rows], 0)


def write_preview(path: Path, batch: dict, out: dict, cfg) -> None:
    img = preview_grid(batch, out, cfg)
    img = cv2.resize(img, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(path), img)
