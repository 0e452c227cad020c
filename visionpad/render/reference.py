"""The rasterizer's slow, obviously-correct stand-ins, to test and benchmark the fast paths against.

* :func:`render_reference`: every pixel, every Gaussian, front to back. Written independently of the stages
  (no tiles, no chunks, no cumprod, no bounding boxes) with exactly the documented rules, so that comparing
  the two tests the fast one.
* :func:`composite_chunk_autograd`: one depth chunk of stage 3 written as plain tensor ops (two cumprods),
  differentiated by autograd; the analytic backward of ``_torch_impl.composite_chunk`` must match it;
  :func:`composite_chunk_checkpoint`: the same, recomputed in backward under ``torch.utils.checkpoint``.
* :func:`rasterize_with`: the PyTorch rasterizer with one of those chunks and/or without tile buckets (one fixed
  chunk for every tile, the unbucketed loop).
"""

from __future__ import annotations

import torch
from torch.utils.checkpoint import checkpoint

from visionpad.render import _torch_impl
from visionpad.render.rendering import validate_inputs
from visionpad.render.constants import (ALPHA_THRESHOLD, EPS2D, FOV_CLAMP_MARGIN, MAX_ALPHA, QUAT_NORM_EPS,
                                        TRANSMITTANCE_THRESHOLD)


def _rotmat(q):
    q = q / torch.sqrt(torch.clamp((q * q).sum(), min=QUAT_NORM_EPS))
    w, x, y, z = q
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
    ])


def render_one(means, quats, scales, opacities, colors, viewmat, K, width, height, near=0.01, far=1e10,
               background=None):
    """One camera of one scene. Returns color [H, W, D], depth [H, W, 1], alpha [H, W, 1]."""
    D = colors.shape[-1]
    dt = means.dtype
    jj, ii = torch.meshgrid(torch.arange(height, dtype=dt), torch.arange(width, dtype=dt), indexing="ij")
    px, py = ii + 0.5, jj + 0.5  # pixel (i, j) is sampled at (i + 0.5, j + 0.5)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    splats = []
    for n in range(means.shape[0]):
        if not opacities[n] > 0:
            continue
        p = viewmat[:3, :3] @ means[n] + viewmat[:3, 3]
        if not (p[2] > near and p[2] < far):
            continue
        Rq = _rotmat(quats[n])
        S = torch.diag(scales[n])
        cov = viewmat[:3, :3] @ (Rq @ S @ S @ Rq.T) @ viewmat[:3, :3].T
        lxp = (width - cx) / fx + FOV_CLAMP_MARGIN * 0.5 * width / fx
        lxn = cx / fx + FOV_CLAMP_MARGIN * 0.5 * width / fx
        lyp = (height - cy) / fy + FOV_CLAMP_MARGIN * 0.5 * height / fy
        lyn = cy / fy + FOV_CLAMP_MARGIN * 0.5 * height / fy
        tx = p[2] * torch.clamp(p[0] / p[2], min=-lxn, max=lxp)
        ty = p[2] * torch.clamp(p[1] / p[2], min=-lyn, max=lyp)
        J = torch.stack([torch.stack([fx / p[2], torch.zeros((), dtype=dt), -fx * tx / p[2] ** 2]),
                         torch.stack([torch.zeros((), dtype=dt), fy / p[2], -fy * ty / p[2] ** 2])])
        cov2 = J @ cov @ J.T + EPS2D * torch.eye(2, dtype=dt)
        inv = torch.linalg.inv(cov2)
        mean2 = torch.stack([fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy])
        splats.append((p[2], n, mean2, inv, opacities[n], colors[n]))
    # front to back; equal depths keep Gaussian index order
    splats.sort(key=lambda s: (float(s[0].detach()), s[1]))
    T = torch.ones(height, width, dtype=dt)
    done = torch.zeros(height, width, dtype=torch.bool)
    col = torch.zeros(height, width, D, dtype=dt)
    dep = torch.zeros(height, width, dtype=dt)
    for z, _, m, inv, o, c in splats:
        dx, dy = px - m[0], py - m[1]
        sigma = 0.5 * (inv[0, 0] * dx * dx + inv[1, 1] * dy * dy) + inv[0, 1] * dx * dy
        alpha = torch.clamp(o * torch.exp(-sigma), max=MAX_ALPHA)
        use = ~done & (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)
        next_T = T * (1 - alpha)
        stop = use & (next_T <= TRANSMITTANCE_THRESHOLD)
        done = done | stop
        use = use & ~stop
        w = torch.where(use, alpha * T, torch.zeros_like(T))
        col = col + w[..., None] * c
        dep = dep + w * z
        T = torch.where(use, next_T, T)
    if background is not None:
        col = col + T[..., None] * background
    return col, dep[..., None], (1 - T)[..., None]


def render_reference(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near=0.01, far=1e10,
                     backgrounds=None):
    """Same signature and output shapes as :func:`visionpad.render.rasterize` (loops everything)."""
    lead = means.shape[:-2]
    N = means.shape[-2]
    V = viewmats.shape[-3]
    m = means.reshape(-1, N, 3)
    outs = []
    for b in range(m.shape[0]):
        per_cam = []
        for v in range(V):
            bg = None if backgrounds is None else backgrounds.reshape(-1, V, colors.shape[-1])[b, v]
            per_cam.append(render_one(m[b], quats.reshape(-1, N, 4)[b], scales.reshape(-1, N, 3)[b],
                                      opacities.reshape(-1, N)[b], colors.reshape(-1, N, colors.shape[-1])[b],
                                      viewmats.reshape(-1, V, 4, 4)[b, v], Ks.reshape(-1, V, 3, 3)[b, v],
                                      width, height, near, far, bg))
        outs.append([torch.stack(x) for x in zip(*per_cam)])
    color, depth, alpha = (torch.stack(x).reshape(*lead, V, height, width, -1) for x in zip(*outs))
    return color, depth, alpha


def composite_chunk_autograd(m2d, conic, opac, feat, valid, pix, T_in, done_in):
    """(acc [t,P,F], T_out [t,P], done_out [t,P]) of one depth chunk (shapes as ``_torch_impl.chunk_weights``)."""
    _, _, _, _, alpha, ok = _torch_impl._chunk_alpha(m2d, conic, opac, valid, pix)   # [t,L,P]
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


CHUNKS = {"analytic": _torch_impl.composite_chunk, "autograd": composite_chunk_autograd,
          "checkpoint": composite_chunk_checkpoint}


def rasterize_with(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near=0.01, far=1e10,
                   backgrounds=None, tile_size=8, chunk=32, chunk_backward="analytic", tile_buckets=True):
    """The PyTorch rasterizer with the chunk of ``chunk_backward`` and, unless ``tile_buckets``, one fixed chunk
    length for every tile (no buckets)."""
    validate_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, backgrounds)
    stages = _torch_impl.torch_stages(CHUNKS[chunk_backward], _torch_impl.CHUNK_BUCKETS if tile_buckets else ())
    return _torch_impl.run_stages(stages, means, quats, scales, opacities, colors, viewmats, Ks, width, height, near,
                                  far, backgrounds, tile_size, chunk)


def volume_render_loop(sdf: torch.Tensor,    # [R, n] SDF at the section points
                       color: torch.Tensor,  # [R, n - 1, 3] interval colours
                       t: torch.Tensor,      # [R, n] section points (depth along the ray)
                       inv_s: float):
    """``render.volume``'s compositing, one ray and one interval at a time with scalar tensor arithmetic (no
    cumprod, no broadcasting): NeuS's interval opacity from the sigmoid of the SDF at its two ends, front-to-back
    transmittance, colour over black, depth at the interval's midpoint. Returns color [R, 3], depth [R], alpha [R]."""
    from visionpad.render.volume import NEUS_EPS

    cols, deps, accs = [], [], []
    for r in range(sdf.shape[0]):
        trans = torch.ones((), dtype=sdf.dtype)
        c = torch.zeros(3, dtype=sdf.dtype)
        z = torch.zeros((), dtype=sdf.dtype)
        a = torch.zeros((), dtype=sdf.dtype)
        for i in range(sdf.shape[1] - 1):
            p0 = 1 / (1 + torch.exp(-sdf[r, i] * inv_s))
            p1 = 1 / (1 + torch.exp(-sdf[r, i + 1] * inv_s))
            alpha = torch.clamp((p0 - p1 + NEUS_EPS) / (p0 + NEUS_EPS), 0.0, 1.0)
            w = alpha * trans
            c = c + w * color[r, i]
            z = z + w * (t[r, i] + t[r, i + 1]) / 2
            a = a + w
            trans = trans * (1 - alpha)
        cols.append(c)
        deps.append(z)
        accs.append(a)
    return torch.stack(cols), torch.stack(deps), torch.stack(accs)


def trilinear_loop(volume: torch.Tensor, pts: torch.Tensor, lo, hi) -> torch.Tensor:
    """Features [P, C] of ``volume`` [C, X, Y, Z] at ``pts`` [P, 3] (metres; voxel i's centre at
    lo + (i + 0.5) size, zero outside the grid): the 8 neighbouring centres weighted one point at a time."""
    C, X, Y, Z = volume.shape
    dims = (X, Y, Z)
    out = []
    for p in pts:
        f = torch.zeros(C, dtype=volume.dtype)
        g = [(float(p[a]) - lo[a]) / ((hi[a] - lo[a]) / dims[a]) - 0.5 for a in range(3)]  # continuous voxel index
        base = [int(torch.floor(torch.tensor(x))) for x in g]
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    i, j, k = base[0] + dx, base[1] + dy, base[2] + dz
                    w = ((1 - abs(g[0] - i)) * (1 - abs(g[1] - j)) * (1 - abs(g[2] - k)))
                    if 0 <= i < X and 0 <= j < Y and 0 <= k < Z:
                        f = f + w * volume[:, i, j, k]
        out.append(f)
    return torch.stack(out)
