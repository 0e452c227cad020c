"""Which Gaussians a backend renders: one rule for all of them (the PyTorch stages, the compiled path, gsplat)."""

from __future__ import annotations

import torch

from visionpad.render.constants import MIN_EXTENT_OPACITY, SANE_LIMIT


def sane_gaussians(means, quats, scales, opac, colors) -> torch.Tensor:  # [B,N,...] -> [B,N] bool
    """Gaussians every parameter of which is finite and whose scale and colour stay below SANE_LIMIT: the
    rest are skipped (they get zero gradient), so one NaN or overflowing Gaussian cannot poison a step."""
    ok = torch.isfinite(opac)
    for t in (means, quats, scales, colors):
        ok &= torch.isfinite(t).all(-1)
    return ok & (scales.abs().amax(-1) < SANE_LIMIT) & (colors.abs().amax(-1) < SANE_LIMIT)


@torch.no_grad()
def usable_gaussians(means, quats, scales, opac, colors) -> torch.Tensor:  # [B,N,...] -> [B,N] bool
    """The Gaussians every backend renders: sane (:func:`sane_gaussians`) and able to reach one 8-bit level."""
    return (opac >= MIN_EXTENT_OPACITY) & sane_gaussians(means, quats, scales, opac, colors)
