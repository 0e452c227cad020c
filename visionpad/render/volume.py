"""Volume rendering of an SDF field along rays (the UniPAD-style baseline arm, ``decoder=volume``): pure tensor
functions, batched over rays. Brute-force stand-in: ``reference.volume_render_loop``.

Per ray (origin ``o``, direction ``d`` with camera z = 1, so the ray parameter ``t`` *is* the camera z depth):
``t`` runs over the part of the ray inside the voxel grid's box, clipped to [near, far] (:func:`ray_box`);
``n`` section points split it into ``n - 1`` intervals. NeuS's discrete opacity of interval i from the SDF at its
two ends, ``alpha_i = clip((Phi(f_i) - Phi(f_{i+1})) / Phi(f_i), 0, 1)`` with ``Phi(x) = sigmoid(inv_s x)``
(:func:`neus_alpha`; the exact form of NeuS eq. 13, so no SDF gradient is needed: torch has no double backward
through ``grid_sample``'s grid, which UniPAD's analytic-gradient variant relies on through its own CUDA sampler).
Compositing front to back (:func:`composite`): ``w_i = alpha_i prod_{j<i} (1 - alpha_j)``; colour ``sum w_i c_i``
over a black background, accumulated depth ``sum w_i t_mid_i`` and opacity ``sum w_i``, as the splatting
rasterizer's outputs (``expected_depth`` divides the two). Importance samples (:func:`importance_samples`) are
drawn from the coarse weights by inverse transform at fixed quantiles (deterministic), without gradient, as NeuS's
up-sampling.
"""

from __future__ import annotations

import torch

RAY_DIR_EPS = 1e-9       # |d| components below this are treated as parallel to a box face (slab test)
NEUS_EPS = 1e-5          # NeuS's (p + eps) / (c + eps): an interval with Phi(f_i) = 0 (deep inside) gets alpha 0
PDF_EPS = 1e-5           # added to every coarse weight, so a ray with no opacity samples uniformly


def ray_box(o: torch.Tensor,      # [R, 3] ray origins
            d: torch.Tensor,      # [R, 3] directions (camera z = 1)
            lo, hi,               # [3] box corners (metres)
            near: float, far: float):
    """(t_in [R], t_out [R], hit [R] bool): the ray's span inside the box, clipped to [near, far] (slab test)."""
    lo = torch.as_tensor(lo, dtype=o.dtype, device=o.device)
    hi = torch.as_tensor(hi, dtype=o.dtype, device=o.device)
    safe = torch.where(d.abs() < RAY_DIR_EPS, torch.full_like(d, RAY_DIR_EPS), d)
    t1, t2 = (lo - o) / safe, (hi - o) / safe
    t_in = torch.minimum(t1, t2).amax(-1).clamp_min(near)
    t_out = torch.maximum(t1, t2).amin(-1).clamp_max(far)
    hit = t_out > t_in
    return t_in, torch.where(hit, t_out, t_in), hit


def uniform_samples(t_in: torch.Tensor, t_out: torch.Tensor, n: int) -> torch.Tensor:  # [R] -> [R, n]
    """``n`` evenly spaced section points from t_in to t_out (both ends included)."""
    u = torch.linspace(0.0, 1.0, n, dtype=t_in.dtype, device=t_in.device)
    return t_in[:, None] + (t_out - t_in)[:, None] * u


def importance_samples(t: torch.Tensor,        # [R, n] sorted section points
                       weights: torch.Tensor,  # [R, n - 1] coarse compositing weights of the intervals
                       k: int) -> torch.Tensor:
    """[R, k] new points drawn from the piecewise-constant density of ``weights`` over the intervals, at the fixed
    quantiles (i + 0.5) / k (no gradient)."""
    with torch.no_grad():
        w = weights + PDF_EPS
        cdf = torch.cumsum(w / w.sum(-1, keepdim=True), -1)
        cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], -1)                     # [R, n]
        u = (torch.arange(k, dtype=t.dtype, device=t.device) + 0.5) / k
        u = u.expand(t.shape[0], k).contiguous()
        i = torch.searchsorted(cdf, u, right=True).clamp(1, t.shape[1] - 1)       # interval i-1 .. i
        c0, c1 = cdf.gather(1, i - 1), cdf.gather(1, i)
        t0, t1 = t.gather(1, i - 1), t.gather(1, i)
        frac = ((u - c0) / (c1 - c0).clamp_min(PDF_EPS)).clamp(0, 1)
        return t0 + frac * (t1 - t0)


def neus_alpha(sdf: torch.Tensor, inv_s) -> torch.Tensor:  # [R, n] SDF at the section points -> [R, n - 1]
    """NeuS's discrete opacity of each interval from the SDF at its ends (outside > 0)."""
    phi = torch.sigmoid(sdf * inv_s)
    prev, nxt = phi[:, :-1], phi[:, 1:]
    return ((prev - nxt + NEUS_EPS) / (prev + NEUS_EPS)).clamp(0.0, 1.0)


def composite(alpha: torch.Tensor,   # [R, n - 1] interval opacities
              color: torch.Tensor,   # [R, n - 1, 3] interval colours
              t_mid: torch.Tensor):  # [R, n - 1] interval depths
    """(color [R, 3], accumulated depth [R], opacity [R], weights [R, n - 1]), front to back."""
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1]], 1), 1)
    w = alpha * trans
    return (w[..., None] * color).sum(1), (w * t_mid).sum(1), w.sum(1), w
