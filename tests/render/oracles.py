"""Slow, obviously-correct stand-ins for the rasterizer's fast paths, to test them against:

* :func:`composite_chunk_autograd`: one depth chunk written as plain tensor ops (two cumprods), differentiated
  by autograd; the analytic backward of ``visionpad.render.rasterize.composite_chunk`` must match it;
* :func:`composite_chunk_checkpoint`: the same, recomputed in backward under ``torch.utils.checkpoint``;
* :func:`rasterize_with`: the whole rasterizer with one of those chunks and/or without tile buckets (one
  fixed chunk for every tile, the unbucketed loop).
"""

from __future__ import annotations

import torch
from torch.utils.checkpoint import checkpoint

from visionpad.render.constants import TRANSMITTANCE_THRESHOLD
from visionpad.render.rasterize import _chunk_alpha, _rasterize, composite_chunk


def composite_chunk_autograd(m2d, conic, opac, feat, valid, pix, T_in, done_in):
    """(acc [t,P,F], T_out [t,P], done_out [t,P]) of one depth chunk (shapes as ``chunk_weights``)."""
    _, _, _, _, alpha, ok = _chunk_alpha(m2d, conic, opac, valid, pix)   # [t,L,P]
    with torch.no_grad():
        # a ray stops before the pair whose next transmittance would be <= the threshold (gsplat)
        T_after = T_in[:, None] * torch.cumprod(1 - alpha, dim=1)
        keep = (T_after > TRANSMITTANCE_THRESHOLD) & ~done_in[:, None]
        stop = (ok & ~keep & ~done_in[:, None]).any(1)
    a_eff = torch.where(keep, alpha, torch.zeros_like(alpha))
    cp = torch.cumprod(1 - a_eff, dim=1)
    T_before = T_in[:, None] * torch.cat([torch.ones_like(cp[:, :1]), cp[:, :-1]], 1)
    w = a_eff * T_before                                                  # [t,L,P]
    return torch.einsum("tkp,tkf->tpf", w, feat), T_in * cp[:, -1], done_in | stop


def composite_chunk_checkpoint(*args):
    if not torch.is_grad_enabled():
        return composite_chunk_autograd(*args)
    return checkpoint(composite_chunk_autograd, *args, use_reentrant=False)


CHUNKS = {"analytic": composite_chunk, "autograd": composite_chunk_autograd, "checkpoint": composite_chunk_checkpoint}


def rasterize_with(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near=0.01, far=1e10,
                   backgrounds=None, tile_size=8, chunk=32, chunk_backward="analytic", tile_buckets=True):
    """``rasterize`` with the chunk of ``chunk_backward`` and, unless ``tile_buckets``, one fixed chunk length."""
    return _rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near, far, backgrounds,
                      tile_size, chunk, CHUNKS[chunk_backward], (2, 4, 8, 16) if tile_buckets else ())
