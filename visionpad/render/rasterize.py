"""Tile-binned, depth-chunked Gaussian compositing: gsplat's semantics in plain PyTorch.

Algorithm (3D Gaussian Splatting, Kerbl et al. 2023, as gsplat implements it): drop Gaussians with opacity <= 0, project the
(camera, Gaussian) pairs in front of the camera (EWA, low-pass), bin them to small tiles with one
stable depth sort plus one stable tile sort, then composite the tiles, grouped in buckets of similar
list length, in chunks of up to ``chunk`` Gaussians, carrying per-pixel transmittance between chunks.
In backward each chunk is recomputed from its inputs and differentiated in closed form (default) or by
autograd under ``torch.utils.checkpoint``, so memory stays bounded by one chunk's ``[tiles, K, P]``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch.utils.checkpoint import checkpoint

from visionpad.precision import full_precision
from visionpad.render.constants import (ALPHA_THRESHOLD, EXPECTED_DEPTH_EPS, MAX_ALPHA, MIN_EXTENT_OPACITY,
                                        TRANSMITTANCE_THRESHOLD)
from visionpad.render.projection import covariance_3d, extent_sigmas, project_ewa


CHUNK_BACKWARDS = ("analytic", "checkpoint", "autograd")
CHUNK_BUCKETS = (2, 4, 8, 16)  # list lengths of the shorter tile buckets (each below ``chunk`` is used)


class RenderOutput(NamedTuple):
    color: torch.Tensor  # [..., V, H, W, D]
    depth: torch.Tensor  # [..., V, H, W, 1] accumulated camera-z depth sum_i w_i z_i
    alpha: torch.Tensor  # [..., V, H, W, 1] 1 - final transmittance


def expected_depth(depth: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Expected depth sum w z / sum w = depth / max(alpha, EXPECTED_DEPTH_EPS)."""
    return depth / alpha.clamp_min(EXPECTED_DEPTH_EPS)


def covered_depth(expected: torch.Tensor, alpha: torch.Tensor, min_alpha: float) -> torch.Tensor:
    """``expected`` depth where the render covers a pixel (alpha > ``min_alpha``), 0 (= no depth) elsewhere.
    Each use names its threshold: evaluation counts any coverage, pictures only clear coverage."""
    return torch.where(alpha > min_alpha, expected, torch.zeros((), dtype=expected.dtype, device=expected.device))


def _validate(means, quats, scales, opacities, colors, viewmats, Ks, width, height, backgrounds):
    lead = means.shape[:-2]
    N = means.shape[-2] if means.dim() >= 2 else -1
    def need(t, name, shape):
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        exp = tuple(lead) + shape
        if t.dim() != len(exp) or any(e != -1 and e != s for e, s in zip(exp, t.shape)):
            raise ValueError(f"{name} must have shape [..., {', '.join(map(str, shape))}] with leading dims "
                             f"{tuple(lead)} (-1 = any), got {tuple(t.shape)}")
    if means.dim() < 2 or means.shape[-1] != 3:
        raise ValueError(f"means must have shape [..., N, 3], got {tuple(means.shape)}")
    need(quats, "quats", (N, 4))
    need(scales, "scales", (N, 3))
    need(opacities, "opacities", (N,))
    need(colors, "colors", (N, -1))
    need(viewmats, "viewmats", (-1, 4, 4))
    V = viewmats.shape[-3]
    need(Ks, "Ks", (V, 3, 3))
    if backgrounds is not None:
        need(backgrounds, "backgrounds", (V, colors.shape[-1]))
    tensors = {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "colors": colors,
               "viewmats": viewmats, "Ks": Ks}
    for name, t in tensors.items():
        if not t.is_floating_point():
            raise ValueError(f"{name} must be floating point, got {t.dtype}")
        if t.dtype != means.dtype:
            raise ValueError(f"{name} has dtype {t.dtype}, means has {means.dtype}: use one dtype")
        if t.device != means.device:
            raise ValueError(f"{name} is on {t.device}, means on {means.device}: use one device")
    if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
        raise ValueError(f"width and height must be positive ints, got {width!r}, {height!r}")


def _chunk_alpha(m2d, conic, opac, valid, pix):
    """Shared by the forward and the analytic backward: dx, dy [t,K,P], exp(-sigma), unclamped alpha,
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


def _composite_chunk(m2d, conic, opac, feat, valid, pix, T_in, done_in):
    """One depth chunk for a set of tiles.

    m2d [t,K,2], conic [t,K,3], opac [t,K], feat [t,K,F], valid [t,K] (bool), pix [t,P,2] pixel
    sample coordinates (image frame), T_in [t,P], done_in [t,P] (bool).
    Returns (acc [t,P,F], T_out [t,P], done_out [t,P]).
    """
    _, _, _, _, alpha, ok = _chunk_alpha(m2d, conic, opac, valid, pix)   # [t,K,P]
    with torch.no_grad():
        # gsplat: a ray stops before the Gaussian whose next_T would be <= threshold. Transmittance
        # is monotone along the list, so "next_T > threshold" is a prefix of the chunk.
        T_after = T_in[:, None] * torch.cumprod(1 - alpha, dim=1)
        keep = (T_after > TRANSMITTANCE_THRESHOLD) & ~done_in[:, None]
        stop = (ok & ~keep & ~done_in[:, None]).any(1)
    a_eff = torch.where(keep, alpha, torch.zeros_like(alpha))
    one_minus = 1 - a_eff
    cp = torch.cumprod(one_minus, dim=1)
    T_before = T_in[:, None] * torch.cat([torch.ones_like(cp[:, :1]), cp[:, :-1]], 1)
    w = a_eff * T_before                                    # [t,K,P]
    acc = torch.einsum("tkp,tkf->tpf", w, feat)
    return acc, T_in * cp[:, -1], done_in | stop


def _fast_weights(m2d, conic, opac, valid, pix, T_in, done_in):
    """:func:`_composite_chunk`'s weights with one cumprod instead of two: the kept pairs are a prefix
    of the chunk, so there prod(1 - a_eff) = prod(1 - alpha), and beyond it w = 0 and transmittance
    stays at its last kept value (the minimum over kept positions: cumprod of factors <= 1 only falls).
    T_before is exact where kept and unused elsewhere."""
    dx, dy, e, raw, alpha, ok = _chunk_alpha(m2d, conic, opac, valid, pix)
    cpa = torch.cumprod(1 - alpha, dim=1)                                  # [t,K,P]
    keep = (T_in[:, None] * cpa > TRANSMITTANCE_THRESHOLD) & ~done_in[:, None]
    T_before = T_in[:, None] * torch.cat([torch.ones_like(cpa[:, :1]), cpa[:, :-1]], 1)
    w = torch.where(keep, alpha * T_before, torch.zeros_like(alpha))
    cp_last = torch.where(keep, cpa, torch.ones_like(cpa)).amin(1)        # [t,P] T_out / T_in
    return dx, dy, e, raw, alpha, ok, keep, T_before, w, cp_last


class _CompositeChunk(torch.autograd.Function):
    """:func:`_composite_chunk` with a hand-derived backward. Why by hand: autograd through the chunk
    (recomputed under ``checkpoint``) records ~30 elementwise [t,K,P] ops and a cumprod backward; the
    closed form needs a few, and it is what gsplat's CUDA backward computes (no library offers it on
    CPU). Forward saves only the inputs and recomputes alpha in backward, as checkpointing did.

    With w_k = a_k T_k, G_k = <dL/dacc, f_k> and S_k = sum_{j>k} w_j G_j + T_out dL/dT_out:
    dL/da_k = T_k G_k - S_k / (1 - a_k),  dL/dT_in = (sum_k w_k G_k + T_out dL/dT_out) / T_in,
    dL/df_k = sum_p w_k dL/dacc; sigma's terms are summed over pixels before the per-Gaussian factors.
    Checked against autograd of :func:`_composite_chunk` and the brute-force reference (tests/render)."""

    @staticmethod
    def forward(ctx, m2d, conic, opac, feat, T_in, valid, pix, done_in):
        _, _, _, _, alpha, ok, keep, T_before, w, cp_last = _fast_weights(m2d, conic, opac, valid, pix, T_in, done_in)
        stop = (ok & ~keep & ~done_in[:, None]).any(1)
        ctx.save_for_backward(m2d, conic, opac, feat, T_in, valid, pix, done_in)
        done_out = done_in | stop
        ctx.mark_non_differentiable(done_out)
        return torch.einsum("tkp,tkf->tpf", w, feat), T_in * cp_last, done_out

    @staticmethod
    def backward(ctx, g_acc, g_T, _g_done):
        m2d, conic, opac, feat, T_in, valid, pix, done_in = ctx.saved_tensors
        dx, dy, e, raw, alpha, ok, keep, T_before, w, cp_last = _fast_weights(m2d, conic, opac, valid, pix, T_in, done_in)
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
        return d_m2d, d_conic, d_opac, d_feat, d_T_in, None, None, None


@full_precision
def rasterize(means: torch.Tensor,      # [..., N, 3] world frame
              quats: torch.Tensor,      # [..., N, 4] (w, x, y, z), need not be normalised
              scales: torch.Tensor,     # [..., N, 3] standard deviations along the local axes
              opacities: torch.Tensor,  # [..., N]
              colors: torch.Tensor,     # [..., N, D]
              viewmats: torch.Tensor,   # [..., V, 4, 4] world -> camera (T_cam_world)
              Ks: torch.Tensor,         # [..., V, 3, 3]
              width: int, height: int,
              near: float = 0.01, far: float = 1e10,
              backgrounds: torch.Tensor | None = None,  # [..., V, D]
              tile_size: int = 8, chunk: int = 32, chunk_backward: str = "analytic", tile_buckets: bool = True,
              stats: dict | None = None) -> RenderOutput:
    """Render every camera of every scene; differentiable w.r.t. all Gaussian parameters.

    Pixel (i, j) (column i, row j) is sampled at (i + 0.5, j + 0.5) in ``Ks``' coordinates, as
    gsplat does. nuScenes/OpenCV intrinsics treat integer coordinates as pixel centres: convert them
    once with :func:`visionpad.geometry.camera.K_opencv_to_raster` where cameras are built.

    Semantics (constants in :mod:`visionpad.render.constants`): Gaussians with opacity <= 0 are
    removed before projection; pairs with camera z <= near or >= far are culled; EWA projection
    with a 0.3 px^2 low-pass; alpha = min(MAX_ALPHA, o exp(-sigma)); alpha < 1/255 skipped;
    front-to-back over a stable depth sort (ties by Gaussian index); a ray stops before the
    Gaussian that would bring its transmittance to <= 1e-4.

    ``depth`` is the accumulated camera-z depth sum_i w_i z_i (the paper's), *not* divided by
    alpha: use :func:`expected_depth` (depth / max(alpha, 1e-10)) for the expected depth.
    ``color`` includes ``backgrounds * (1 - alpha)`` when backgrounds are given.
    ``chunk_backward``: "analytic" (closed-form backward of each chunk, recomputed from its inputs),
    "checkpoint" (the chunk recomputed under ``torch.utils.checkpoint`` and differentiated by
    autograd) or "autograd" (no recomputation; memory grows with the whole image's pairs). The three
    give the same gradients up to rounding (tests/render).
    ``tile_buckets``: composite tiles in buckets of similar list length (fewer padded pairs, more
    chunk calls; off = one fixed ``chunk`` for every tile, which may suit a GPU better).
    ``stats`` (optional dict) receives counts for benchmarks: gaussians kept, visible pairs,
    tile intersections and evaluated Gaussian-pixel pairs.
    """
    _validate(means, quats, scales, opacities, colors, viewmats, Ks, width, height, backgrounds)
    if chunk_backward not in CHUNK_BACKWARDS:
        raise ValueError(f"chunk_backward must be one of {CHUNK_BACKWARDS}, got {chunk_backward!r}")
    lead = means.shape[:-2]
    N, D, V = means.shape[-2], colors.shape[-1], viewmats.shape[-3]
    B = math.prod(lead) if lead else 1
    dev, dt = means.device, means.dtype
    means_f, quats_f, scales_f = means.reshape(B, N, 3), quats.reshape(B, N, 4), scales.reshape(B, N, 3)
    opac_f, colors_f = opacities.reshape(B, N), colors.reshape(B, N, D)
    view_f, K_f = viewmats.reshape(B, V, 4, 4), Ks.reshape(B, V, 3, 3)

    # 1. opacity filter (the paper's): removed, not zeroed. Pairs are enumerated (b, n) then v.
    b_idx, n_idx = torch.nonzero(opac_f > 0, as_tuple=True)
    Mg = b_idx.numel()
    cov_world = covariance_3d(quats_f[b_idx, n_idx], scales_f[b_idx, n_idx])      # [Mg,3,3]
    pb = b_idx.repeat_interleave(V)
    pg = torch.arange(Mg, device=dev).repeat_interleave(V)
    pv = torch.arange(V, device=dev).repeat(Mg)
    R = view_f[pb, pv, :3, :3]
    p_cam = (R @ means_f[pb, n_idx[pg]][..., None])[..., 0] + view_f[pb, pv, :3, 3]
    with torch.no_grad():
        front = (p_cam[:, 2] > near) & (p_cam[:, 2] < far) & (opac_f[pb, n_idx[pg]] >= MIN_EXTENT_OPACITY)
    sel = torch.nonzero(front, as_tuple=True)[0]
    pb, pg, pv, p_cam, R = pb[sel], pg[sel], pv[sel], p_cam[sel], R[sel]
    # 2. EWA projection of the surviving pairs
    cov_cam = R @ cov_world[pg] @ R.transpose(-1, -2)
    m2d, cov2d, conic = project_ewa(p_cam, cov_cam, K_f[pb, pv], width, height)
    opac = opac_f[pb, n_idx[pg]]
    feat = torch.cat([colors_f[pb, n_idx[pg]], p_cam[:, 2:3]], -1)                # [M, D+1]
    ts = tile_size
    tiles_x, tiles_y = -(-width // ts), -(-height // ts)
    with torch.no_grad():
        ext = extent_sigmas(opac)
        rx = torch.ceil(ext * torch.sqrt(cov2d[:, 0, 0]))
        ry = torch.ceil(ext * torch.sqrt(cov2d[:, 1, 1]))
        # pixel indices whose sample point i + 0.5 lies within [m - r, m + r]
        ix0 = torch.ceil(m2d[:, 0] - rx - 0.5)
        ix1 = torch.floor(m2d[:, 0] + rx - 0.5)
        iy0 = torch.ceil(m2d[:, 1] - ry - 0.5)
        iy1 = torch.floor(m2d[:, 1] + ry - 0.5)
        on = (ix1 >= 0) & (ix0 <= width - 1) & (iy1 >= 0) & (iy0 <= height - 1) & (ix1 >= ix0) & (iy1 >= iy0)
        tx0 = (ix0.clamp(0, width - 1) // ts).long()
        tx1 = (ix1.clamp(0, width - 1) // ts).long()
        ty0 = (iy0.clamp(0, height - 1) // ts).long()
        ty1 = (iy1.clamp(0, height - 1) // ts).long()
        # 3. binning: stable depth sort, expand to tiles in that order, stable sort by tile id
        order = torch.nonzero(on, as_tuple=True)[0]
        order = order[torch.argsort(p_cam[order, 2].detach(), stable=True)]
        nx = tx1[order] - tx0[order] + 1
        ny = ty1[order] - ty0[order] + 1
        cnt = nx * ny
        rep = torch.repeat_interleave(order, cnt)
        start = torch.cumsum(cnt, 0) - cnt
        local = torch.arange(rep.numel(), device=dev) - torch.repeat_interleave(start, cnt)
        nxr = torch.repeat_interleave(nx, cnt)
        tx = tx0[rep] + local % nxr
        ty = ty0[rep] + local // nxr
        tile_id = ((pb[rep] * V + pv[rep]) * tiles_y + ty) * tiles_x + tx
        perm = torch.argsort(tile_id, stable=True)
        isect = rep[perm]
        tile_sorted = tile_id[perm]
        active, counts = torch.unique_consecutive(tile_sorted, return_counts=True)
        starts = torch.cumsum(counts, 0) - counts
    n_total_tiles = B * V * tiles_y * tiles_x
    P = ts * ts
    nt = active.numel()
    # pixel sample coordinates of every active tile
    loc = torch.arange(P, device=dev)
    tx_a = (active % tiles_x) * ts
    ty_a = ((active // tiles_x) % tiles_y) * ts
    pix = torch.stack([tx_a[:, None] + (loc % ts)[None] + 0.5, ty_a[:, None] + (loc // ts)[None] + 0.5], -1).to(dt)
    acc = torch.zeros(nt, P, D + 1, dtype=dt, device=dev)
    T = torch.ones(nt, P, dtype=dt, device=dev)
    done = torch.zeros(nt, P, dtype=torch.bool, device=dev)
    max_count = int(counts.max()) if nt else 0
    # Tiles are independent, so they are composited in buckets of similar list length, each with a
    # chunk as long as its longest list (up to ``chunk``): one fixed chunk padded most tiles' short
    # lists (57 % of the evaluated pairs were padding at the cpu-tiny scale, RESULTS.md).
    sizes = ([s for s in CHUNK_BUCKETS if s < chunk] if tile_buckets else []) + [chunk]
    lo = 0
    for i, K in enumerate(sizes):
        hi = K if i < len(sizes) - 1 else max_count
        with torch.no_grad():
            members = torch.nonzero((counts > lo) & (counts <= hi), as_tuple=True)[0]
        lo = hi
        if members.numel() == 0:
            continue
        ar = torch.arange(K, device=dev)
        for k0 in range(0, hi, K):
            with torch.no_grad():
                live = members[(counts[members] > k0) & ~done[members].all(1)]
            if live.numel() == 0:
                break
            j = k0 + ar[None]                                   # [t,K]
            valid = j < counts[live, None]
            gi = isect[(starts[live, None] + j).clamp(max=isect.numel() - 1)]
            args = (m2d[gi], conic[gi], opac[gi], feat[gi], valid, pix[live], T[live], done[live])
            if chunk_backward == "analytic":  # also without grad: its forward is the faster one
                d_acc, T_new, done_new = _CompositeChunk.apply(*args[:4], args[6], args[4], args[5], args[7])
            elif chunk_backward == "autograd" or not torch.is_grad_enabled():
                d_acc, T_new, done_new = _composite_chunk(*args)
            else:
                d_acc, T_new, done_new = checkpoint(_composite_chunk, *args, use_reentrant=False)
            if stats is not None:
                stats["evaluated_pairs"] = stats.get("evaluated_pairs", 0) + live.numel() * K * P
            acc = acc.index_add(0, live, d_acc)
            T = T.index_copy(0, live, T_new)
            done = done.index_copy(0, live, done_new)
    if stats is not None:
        stats.update(gaussians_kept=Mg, visible_pairs=int(order.numel()), tile_intersections=int(isect.numel()))
    # 4. scatter tiles back into images
    full_acc = torch.zeros(n_total_tiles, P, D + 1, dtype=dt, device=dev).index_copy(0, active, acc)
    full_T = torch.ones(n_total_tiles, P, dtype=dt, device=dev).index_copy(0, active, T)

    def to_image(x, ch):  # [tiles, P, ch] -> [B, V, H, W, ch]
        x = x.reshape(B, V, tiles_y, tiles_x, ts, ts, ch).permute(0, 1, 2, 4, 3, 5, 6)
        return x.reshape(B, V, tiles_y * ts, tiles_x * ts, ch)[:, :, :height, :width]

    img = to_image(full_acc, D + 1)
    Tim = to_image(full_T[..., None], 1)
    color = img[..., :D]
    if backgrounds is not None:
        color = color + Tim * backgrounds.reshape(B, V, 1, 1, D)
    out_shape = tuple(lead) + (V, height, width)
    return RenderOutput(color.reshape(*out_shape, D), img[..., D:].reshape(*out_shape, 1),
                        (1 - Tim).reshape(*out_shape, 1))
