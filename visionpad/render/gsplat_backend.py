"""``backend="gsplat"``: the rasterizer through gsplat's CUDA kernels (``pip install visionpad[gsplat]``, CUDA).

gsplat is the library whose semantics the PyTorch path reproduces (``_torch_impl.py``), so this backend is the same
function with the same conventions: pixel (i, j) sampled at (i + 0.5, j + 0.5) in ``Ks``' coordinates, the
EPS2D low-pass, the FOV clamp, the opacity-aware extent, alpha < 1/255 skipped, a ray stopping before its
transmittance reaches 1e-4, ``near``/``far`` culling, depth as accumulated camera z sum_i w_i z_i
(``render_mode="RGB+D"``), backgrounds added as ``background * (1 - alpha)``. Gaussians the PyTorch path skips
(non-finite or beyond SANE_LIMIT, opacity below one 8-bit level) are given zero opacity and harmless parameters
here, so they are culled by gsplat and get zero gradient; a zero quaternion is the identity rotation, as there.
float32 only (gsplat's kernels are single precision).

One difference is compiled into gsplat's kernels and cannot be set from outside: alpha is clamped at 0.999
there, at MAX_ALPHA = 0.99 here. Renders agree wherever opacity * exp(-sigma) <= 0.99, i.e. everywhere for
Gaussians of opacity <= 0.99; ``tests/render/test_gsplat.py`` compares the two on such scenes.
"""

from __future__ import annotations

import importlib.util

import torch

from visionpad.render.constants import EPS2D, QUAT_NORM_EPS
from visionpad.render.culling import usable_gaussians
from visionpad.render.types import RenderCounts, RenderOutput


def available() -> bool:
    return importlib.util.find_spec("gsplat") is not None


def rasterize_gsplat(means, quats, scales, opacities, colors, viewmats, Ks, width: int, height: int, near: float,
                     far: float, backgrounds, tile_size: int) -> RenderOutput:
    """:func:`visionpad.render.rasterize` on CUDA through ``gsplat.rasterization``; the shapes are that function's
    ([..., N, *] Gaussians, [..., V, *] cameras); counts' evaluated_pairs is 0 (gsplat does not report it)."""
    import gsplat  # optional: imported where this backend runs

    usable = usable_gaussians(means, quats, scales, opacities, colors)
    u = usable[..., None]
    # skipped Gaussians: a unit quaternion, unit scale, zero opacity and colour, at the origin (gsplat culls them at
    # opacity < 1/255 in its projection; torch.where gives them zero gradient)
    means = torch.where(u, means, torch.zeros_like(means))
    # a zero quaternion is the identity rotation here (projection.quat_to_rotmat); gsplat would divide by its norm
    u_rot = u & ((quats * quats).sum(-1, keepdim=True) > QUAT_NORM_EPS)
    quats = torch.where(u_rot, quats, torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=quats.dtype, device=quats.device))
    scales = torch.where(u, scales, torch.ones_like(scales))
    colors = torch.where(u, colors, torch.zeros_like(colors))
    opacities = torch.where(usable, opacities, torch.zeros_like(opacities))
    rgbd, alpha, meta = gsplat.rasterization(
        means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane=near, far_plane=far,
        eps2d=EPS2D, tile_size=tile_size, backgrounds=backgrounds, render_mode="RGB+D", packed=True,
        rasterize_mode="classic", radius_clip=0.0)
    radii = meta["radii"]
    visible = int((radii > 0).all(-1).sum()) if radii.dim() > 1 else int((radii > 0).sum())
    counts = RenderCounts(gaussians_kept=int(usable.sum()), visible_pairs=visible,
                          tile_intersections=int(meta["flatten_ids"].numel()), evaluated_pairs=0)
    return RenderOutput(rgbd[..., :-1], rgbd[..., -1:], alpha, counts)
