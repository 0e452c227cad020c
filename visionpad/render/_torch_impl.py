"""The rasterizer's stages in plain PyTorch: gsplat's semantics, the definition every other backend is tested
against (``tests/render``).

The algorithm of 3D Gaussian Splatting (Kerbl et al. 2023) as gsplat implements it, in four stages:

1. :func:`project`: the (camera, Gaussian) pairs in front of each camera, EWA-projected with a low-pass;
2. :func:`bin_to_tiles`: each pair's footprint expanded to the tiles it touches, in one stable depth sort
   plus one stable tile sort, so every tile holds its pairs front to back;
3. :func:`composite_tiles`: tiles composited in buckets of similar list length, each in depth chunks of up
   to ``chunk`` pairs, carrying per-pixel transmittance between chunks. Each chunk's backward recomputes
   the chunk from its inputs and differentiates it in closed form (:class:`_CompositeChunk`), so memory
   stays bounded by one chunk's ``[tiles, length, P]``;
4. :func:`assemble_images`: tiles scattered back into ``[..., V, H, W, D]`` images.

Only invisible Gaussians are skipped here (opacity below one 8-bit level can never show); the paper's
rule "opacity <= 0 is removed" is the model's (``model/visionpad.py``). Oracles of the chunk (autograd,
checkpointed autograd) and of the unbucketed loop live in :mod:`visionpad.render.reference`.

:class:`Stages` names a backend's stage implementations; :func:`run_stages` runs them in order (the PyTorch
ones here, the compiled ones of :mod:`visionpad.render.compiled`).
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import torch

from visionpad.render.constants import ALPHA_THRESHOLD, MAX_ALPHA, TRANSMITTANCE_THRESHOLD
from visionpad.render.culling import usable_gaussians
from visionpad.render.projection import covariance_3d, extent_sigmas, project_ewa
from visionpad.render.types import Projected, RenderCounts, RenderOutput, Tiles

CHUNK_BUCKETS = (2, 4, 8, 16)  # list lengths of the shorter tile buckets (each below ``chunk`` is used)


def _chunk_alpha(m2d, conic, opac, valid, pix):
    """The chunk's alphas (shapes in :func:`chunk_weights`): dx, dy [t,L,P], exp(-sigma), unclamped alpha,
    clamped and masked alpha, ok (the pair counts)."""
    dx = pix[:, None, :, 0] - m2d[:, :, None, 0]
    dy = pix[:, None, :, 1] - m2d[:, :, None, 1]
    a, b, c = conic[..., 0, None], conic[..., 1, None], conic[..., 2, None]
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    e = torch.exp(-sigma)
    raw = opac[..., None] * e
    alpha = torch.clamp(raw, max=MAX_ALPHA)
    ok = valid[..., None] & (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)
    return dx, dy, e, raw, torch.where(ok, alpha, torch.zeros_like(alpha)), ok


def chunk_weights(m2d, conic, opac, valid, pix, T_in, done_in):
    """Compositing weights of one depth chunk of ``L`` pairs for ``t`` tiles of ``P`` pixels.

    m2d [t,L,2], conic [t,L,3], opac [t,L], valid [t,L] (bool), pix [t,P,2] pixel sample coordinates,
    T_in [t,P] transmittance before the chunk, done_in [t,P] (bool, the ray has stopped).
    A ray stops before the pair whose transmittance after it would be <= TRANSMITTANCE_THRESHOLD
    (gsplat); transmittance only falls along the list, so the kept pairs are a prefix of the chunk:
    there prod(1 - a_eff) = prod(1 - alpha), beyond it w = 0 and transmittance stays at its last kept
    value (the minimum over kept positions). T_before is exact where kept and unused elsewhere."""
    dx, dy, e, raw, alpha, ok = _chunk_alpha(m2d, conic, opac, valid, pix)
    cpa = torch.cumprod(1 - alpha, dim=1)                                  # [t,K,P]
    keep = (T_in[:, None] * cpa > TRANSMITTANCE_THRESHOLD) & ~done_in[:, None]
    T_before = T_in[:, None] * torch.cat([torch.ones_like(cpa[:, :1]), cpa[:, :-1]], 1)
    w = torch.where(keep, alpha * T_before, torch.zeros_like(alpha))
    cp_last = torch.where(keep, cpa, torch.ones_like(cpa)).amin(1)        # [t,P] T_out / T_in
    return dx, dy, e, raw, alpha, ok, keep, T_before, w, cp_last


class _CompositeChunk(torch.autograd.Function):
    """One depth chunk: (acc [t,P,F], T_out [t,P], done_out [t,P]) from :func:`chunk_weights`' inputs and the
    features feat [t,L,F], with a hand-derived backward. Why by hand: autograd through the chunk
    (recomputed under ``checkpoint``) records ~30 elementwise [t,L,P] ops and a cumprod backward; the
    closed form needs a few, and it is what gsplat's CUDA backward computes (no library offers it on
    CPU). Forward saves only the inputs and recomputes alpha in backward.

    With w_k = a_k T_k, G_k = <dL/dacc, f_k> and S_k = sum_{j>k} w_j G_j + T_out dL/dT_out:
    dL/da_k = T_k G_k - S_k / (1 - a_k),  dL/dT_in = (sum_k w_k G_k + T_out dL/dT_out) / T_in,
    dL/df_k = sum_p w_k dL/dacc; sigma's terms are summed over pixels before the per-Gaussian factors.
    Checked against autograd of the same chunk and the brute-force reference (tests/render)."""

    @staticmethod
    def forward(ctx, m2d, conic, opac, feat, valid, pix, T_in, done_in):
        _, _, _, _, alpha, ok, keep, T_before, w, cp_last = chunk_weights(m2d, conic, opac, valid, pix, T_in, done_in)
        stop = (ok & ~keep & ~done_in[:, None]).any(1)
        ctx.save_for_backward(m2d, conic, opac, feat, valid, pix, T_in, done_in)
        done_out = done_in | stop
        ctx.mark_non_differentiable(done_out)
        return torch.einsum("tkp,tkf->tpf", w, feat), T_in * cp_last, done_out

    @staticmethod
    def backward(ctx, g_acc, g_T, _g_done):
        m2d, conic, opac, feat, valid, pix, T_in, done_in = ctx.saved_tensors
        dx, dy, e, raw, alpha, ok, keep, T_before, w, cp_last = chunk_weights(m2d, conic, opac, valid, pix, T_in, done_in)
        one_minus = 1 - alpha                                              # >= 1 - MAX_ALPHA; = 1 - a_eff where kept
        if g_acc is None:
            g_acc = torch.zeros(*T_in.shape, feat.shape[-1], dtype=feat.dtype, device=feat.device)
        if g_T is None:
            g_T = torch.zeros_like(T_in)
        G = torch.einsum("tpf,tkf->tkp", g_acc, feat)
        d_feat = torch.einsum("tkp,tpf->tkf", w, g_acc)
        wG = w * G
        total = wG.sum(1, keepdim=True)                                    # [t,1,P]
        tail = (T_in * cp_last * g_T)[:, None]                             # T_out dL/dT_out
        after = total - torch.cumsum(wG, 1)                                # sum_{j>k} w_j G_j
        d_a = T_before * G - (after + tail) / one_minus                   # used where kept only
        # T_in > TRANSMITTANCE_THRESHOLD for every ray still compositing, so the division is safe
        d_T_in = total[:, 0] / T_in + cp_last * g_T
        # through a = clamp(o exp(-sigma), max): only where the pair counted and was not clamped
        d_raw = torch.where(keep & ok & (raw <= MAX_ALPHA), d_a, torch.zeros_like(d_a))
        d_opac = (d_raw * e).sum(-1)
        d_sigma = -d_raw * raw
        sx, sy = d_sigma * dx, d_sigma * dy
        Sx, Sy = sx.sum(-1), sy.sum(-1)                                    # [t,K]
        d_conic = torch.stack([0.5 * (sx * dx).sum(-1), (sx * dy).sum(-1), 0.5 * (sy * dy).sum(-1)], -1)
        a, b, c = conic[..., 0], conic[..., 1], conic[..., 2]
        d_m2d = torch.stack([-(a * Sx + b * Sy), -(c * Sy + b * Sx)], -1)
        return d_m2d, d_conic, d_opac, d_feat, None, None, d_T_in, None



composite_chunk = _CompositeChunk.apply  # (m2d, conic, opac, feat, valid, pix, T_in, done_in) -> (acc, T_out, done_out)


def project(means, quats, scales, opac, colors,   # [B,N,3], [B,N,4], [B,N,3], [B,N], [B,N,D]
            viewmats, Ks,                         # [B,V,4,4], [B,V,3,3]
            width: int, height: int, near: float, far: float) -> Projected:
    """Stage 1. Pairs are enumerated (b, n) then v; a Gaussian too faint to reach one 8-bit level anywhere is
    skipped (invisible), pairs with camera z <= near or >= far are culled."""
    V = viewmats.shape[1]
    dev = means.device
    b_idx, n_idx = torch.nonzero(usable_gaussians(means, quats, scales, opac, colors), as_tuple=True)
    Mg = b_idx.numel()
    cov_world = covariance_3d(quats[b_idx, n_idx], scales[b_idx, n_idx])          # [Mg,3,3]
    pb = b_idx.repeat_interleave(V)
    pg = torch.arange(Mg, device=dev).repeat_interleave(V)
    pv = torch.arange(V, device=dev).repeat(Mg)
    R = viewmats[pb, pv, :3, :3]
    p_cam = (R @ means[pb, n_idx[pg]][..., None])[..., 0] + viewmats[pb, pv, :3, 3]
    with torch.no_grad():
        front = (p_cam[:, 2] > near) & (p_cam[:, 2] < far)
    sel = torch.nonzero(front, as_tuple=True)[0]
    pb, pg, pv, p_cam, R = pb[sel], pg[sel], pv[sel], p_cam[sel], R[sel]
    cov_cam = R @ cov_world[pg] @ R.transpose(-1, -2)
    m2d, cov2d, conic = project_ewa(p_cam, cov_cam, Ks[pb, pv], width, height)
    feat = torch.cat([colors[pb, n_idx[pg]], p_cam[:, 2:3]], -1)                 # [M, D+1]
    return Projected(pb, pv, m2d, cov2d, conic, opac[pb, n_idx[pg]], feat, Mg)


@torch.no_grad()
def bin_to_tiles(pr: Projected, width: int, height: int, tile_size: int, n_views: int) -> Tiles:
    """Stage 2. A pair touches the tiles of the pixels whose sample point (i + 0.5) lies within its
    opacity-aware extent; lists are front to back (stable depth sort, then stable tile sort)."""
    ts = tile_size
    tiles_x, tiles_y = -(-width // ts), -(-height // ts)
    ext = extent_sigmas(pr.opac)
    rx = torch.ceil(ext * torch.sqrt(pr.cov2d[:, 0, 0]))
    ry = torch.ceil(ext * torch.sqrt(pr.cov2d[:, 1, 1]))
    ix0 = torch.ceil(pr.m2d[:, 0] - rx - 0.5)
    ix1 = torch.floor(pr.m2d[:, 0] + rx - 0.5)
    iy0 = torch.ceil(pr.m2d[:, 1] - ry - 0.5)
    iy1 = torch.floor(pr.m2d[:, 1] + ry - 0.5)
    on = (ix1 >= 0) & (ix0 <= width - 1) & (iy1 >= 0) & (iy0 <= height - 1) & (ix1 >= ix0) & (iy1 >= iy0)
    tx0 = (ix0.clamp(0, width - 1) // ts).long()
    tx1 = (ix1.clamp(0, width - 1) // ts).long()
    ty0 = (iy0.clamp(0, height - 1) // ts).long()
    ty1 = (iy1.clamp(0, height - 1) // ts).long()
    order = torch.nonzero(on, as_tuple=True)[0]
    order = order[torch.argsort(pr.feat[order, -1].detach(), stable=True)]      # by camera z
    nx = tx1[order] - tx0[order] + 1
    ny = ty1[order] - ty0[order] + 1
    cnt = nx * ny
    rep = torch.repeat_interleave(order, cnt)
    start = torch.cumsum(cnt, 0) - cnt
    local = torch.arange(rep.numel(), device=rep.device) - torch.repeat_interleave(start, cnt)
    nxr = torch.repeat_interleave(nx, cnt)
    tx = tx0[rep] + local % nxr
    ty = ty0[rep] + local // nxr
    tile_id = ((pr.b[rep] * n_views + pr.v[rep]) * tiles_y + ty) * tiles_x + tx
    perm = torch.argsort(tile_id, stable=True)
    active, counts = torch.unique_consecutive(tile_id[perm], return_counts=True)
    return Tiles(rep[perm], active, counts, torch.cumsum(counts, 0) - counts, tiles_x, tiles_y, int(order.numel()))


def composite_tiles(pr: Projected, tl: Tiles, tile_size: int, chunk: int, chunk_fn: Callable = composite_chunk,
                    buckets=CHUNK_BUCKETS):
    """Stage 3: (acc [tiles, P, D+1], T [tiles, P], evaluated pairs) of every active tile. Tiles are
    independent, so they are composited in buckets of similar list length, each with a chunk as long as
    its longest list (up to ``chunk``): one fixed chunk padded most tiles' short lists (57 % of the
    evaluated pairs were padding at the cpu-tiny scale, benchmarks/results/rendering.md)."""
    ts, dev, dt = tile_size, pr.m2d.device, pr.m2d.dtype
    P, nt, F = ts * ts, tl.active.numel(), pr.feat.shape[-1]
    loc = torch.arange(P, device=dev)
    tx_a = (tl.active % tl.tiles_x) * ts
    ty_a = ((tl.active // tl.tiles_x) % tl.tiles_y) * ts
    pix = torch.stack([tx_a[:, None] + (loc % ts)[None] + 0.5, ty_a[:, None] + (loc // ts)[None] + 0.5], -1).to(dt)
    acc = torch.zeros(nt, P, F, dtype=dt, device=dev)
    T = torch.ones(nt, P, dtype=dt, device=dev)
    done = torch.zeros(nt, P, dtype=torch.bool, device=dev)
    counts, starts, pairs = tl.counts, tl.starts, tl.pairs
    max_count = int(counts.max()) if nt else 0
    evaluated = 0
    sizes = [s for s in buckets if s < chunk] + [chunk]
    lo = 0
    for i, length in enumerate(sizes):
        hi = length if i < len(sizes) - 1 else max_count
        with torch.no_grad():
            members = torch.nonzero((counts > lo) & (counts <= hi), as_tuple=True)[0]
        lo = hi
        if members.numel() == 0:
            continue
        ar = torch.arange(length, device=dev)
        for k0 in range(0, hi, length):
            with torch.no_grad():
                live = members[(counts[members] > k0) & ~done[members].all(1)]
            if live.numel() == 0:
                break
            j = k0 + ar[None]                                   # [t,L]
            valid = j < counts[live, None]
            gi = pairs[(starts[live, None] + j).clamp(max=pairs.numel() - 1)]
            d_acc, T_new, done_new = chunk_fn(pr.m2d[gi], pr.conic[gi], pr.opac[gi], pr.feat[gi], valid, pix[live],
                                              T[live], done[live])
            evaluated += live.numel() * length * P
            acc = acc.index_add(0, live, d_acc)
            T = T.index_copy(0, live, T_new)
            done = done.index_copy(0, live, done_new)
    return acc, T, evaluated


def assemble_images(acc, T, tl: Tiles, B: int, V: int, width: int, height: int, tile_size: int,
                    backgrounds=None):
    """Stage 4: tiles -> (color [B,V,H,W,D], depth [B,V,H,W,1], alpha [B,V,H,W,1])."""
    ts, F = tile_size, acc.shape[-1]
    n_tiles = B * V * tl.tiles_y * tl.tiles_x
    full_acc = torch.zeros(n_tiles, ts * ts, F, dtype=acc.dtype, device=acc.device).index_copy(0, tl.active, acc)
    full_T = torch.ones(n_tiles, ts * ts, dtype=T.dtype, device=T.device).index_copy(0, tl.active, T)

    def to_image(x, ch):  # [tiles, P, ch] -> [B, V, H, W, ch]
        x = x.reshape(B, V, tl.tiles_y, tl.tiles_x, ts, ts, ch).permute(0, 1, 2, 4, 3, 5, 6)
        return x.reshape(B, V, tl.tiles_y * ts, tl.tiles_x * ts, ch)[:, :, :height, :width]

    img = to_image(full_acc, F)
    Tim = to_image(full_T[..., None], 1)
    color = img[..., :F - 1]
    if backgrounds is not None:
        color = color + Tim * backgrounds.reshape(B, V, 1, 1, F - 1)
    return color, img[..., F - 1:], 1 - Tim


class Stages(NamedTuple):
    """A backend's implementations of stages 1-3 (stage 4 is shared); ``composite_tiles(pr, tiles, tile_size,
    chunk)`` returns (acc, T, evaluated pairs)."""

    project: Callable
    bin_to_tiles: Callable
    composite_tiles: Callable


def torch_stages(chunk_fn: Callable = composite_chunk, buckets=CHUNK_BUCKETS) -> Stages:
    """The PyTorch stages; another ``chunk_fn`` or ``buckets`` gives the tests' and benchmarks' oracles
    (:mod:`visionpad.render.reference`)."""
    return Stages(project, bin_to_tiles,
                  lambda pr, tl, tile_size, chunk: composite_tiles(pr, tl, tile_size, chunk, chunk_fn, buckets))


TORCH_STAGES = torch_stages()


def run_stages(stages: Stages, means, quats, scales, opacities, colors, viewmats, Ks, width, height, near, far,
               backgrounds, tile_size, chunk) -> RenderOutput:
    """Stages 1-4 on inputs already checked (shapes of :func:`visionpad.render.rasterize`)."""
    lead = means.shape[:-2]
    N, D, V = means.shape[-2], colors.shape[-1], viewmats.shape[-3]
    B = math.prod(lead) if lead else 1
    pr = stages.project(means.reshape(B, N, 3), quats.reshape(B, N, 4), scales.reshape(B, N, 3),
                        opacities.reshape(B, N), colors.reshape(B, N, D), viewmats.reshape(B, V, 4, 4),
                        Ks.reshape(B, V, 3, 3), width, height, near, far)
    tl = stages.bin_to_tiles(pr, width, height, tile_size, V)
    acc, T, evaluated = stages.composite_tiles(pr, tl, tile_size, chunk)
    color, depth, alpha = assemble_images(acc, T, tl, B, V, width, height, tile_size, backgrounds)
    out_shape = tuple(lead) + (V, height, width)
    counts = RenderCounts(pr.gaussians_kept, tl.visible_pairs, int(tl.pairs.numel()), evaluated)
    return RenderOutput(color.reshape(*out_shape, D), depth.reshape(*out_shape, 1), alpha.reshape(*out_shape, 1),
                        counts)
