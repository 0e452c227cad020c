"""Voxel grids stored as [B, C, X, Y, Z] and the velocity warp (pure functions)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from visionpad.precision import full_precision


def voxel_centres(grid_min, grid_max, dims, device=None, dtype=torch.float32) -> torch.Tensor:
    """Centres [X, Y, Z, 3] in metres: ``min + (index + 0.5) * voxel_size``."""
    axes = [torch.linspace(lo + (hi - lo) / n / 2, hi - (hi - lo) / n / 2, n, device=device, dtype=dtype)
            for lo, hi, n in zip(grid_min, grid_max, dims)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)


def metric_to_grid_sample(p: torch.Tensor, grid_min, grid_max) -> torch.Tensor:  # [..., 3] (x, y, z) metres
    """Normalised coordinates for ``grid_sample`` on a volume stored as [B, C, X, Y, Z].

    With align_corners=False, -1 and +1 are the outer faces of the grid: ``2 (p - min) / (max - min) - 1``.
    grid_sample reads the last axis as (W, H, D) = (Z, Y, X) for a [N, C, D=X, H=Y, W=Z] input, so
    the metric (x, y, z) is reversed to (z, y, x).
    """
    lo = torch.as_tensor(grid_min, dtype=p.dtype, device=p.device)
    hi = torch.as_tensor(grid_max, dtype=p.dtype, device=p.device)
    n = 2 * (p - lo) / (hi - lo) - 1
    return n.flip(-1)


def sample_volume(volume: torch.Tensor,   # [B, C, X, Y, Z]
                  points: torch.Tensor,   # [B, X', Y', Z', 3] metric sample positions
                  grid_min, grid_max) -> torch.Tensor:
    """Trilinear samples [B, C, X', Y', Z'] (zeros outside). Never 'nearest': that has no gradient
    with respect to the sample positions, so a velocity head would learn nothing from the warp."""
    g = metric_to_grid_sample(points, grid_min, grid_max)
    return F.grid_sample(volume, g, mode="bilinear", padding_mode="zeros", align_corners=False)


def _source_points(volume, T_src_tgt, grid_min, grid_max) -> torch.Tensor:
    """Every target voxel centre q moved into the source frame, ``T_src_tgt q``: [B, X, Y, Z, 3]."""
    X, Y, Z = volume.shape[2:]
    q = voxel_centres(grid_min, grid_max, (X, Y, Z), volume.device, volume.dtype)        # [X,Y,Z,3]
    T = T_src_tgt.to(volume.dtype)
    return torch.einsum("bij,xyzj->bxyzi", T[:, :3, :3], q) + T[:, None, None, None, :3, 3]


@full_precision
def ego_warp_volume(volume: torch.Tensor,     # [B, C, X, Y, Z] in a source ego frame (e.g. a historical frame's)
                    T_src_tgt: torch.Tensor,  # [B, 4, 4] target ego frame -> source ego frame
                    grid_min, grid_max) -> torch.Tensor:
    """The volume resampled on the target frame's grid (the rigid part of ``warp_volume``): V_tgt(q) =
    V(T_src_tgt q), trilinear, zeros where q falls outside the source grid. A static scene encoded in the source
    frame lands where the target frame sees it."""
    return sample_volume(volume, _source_points(volume, T_src_tgt, grid_min, grid_max), grid_min, grid_max)


@full_precision
def warp_volume(volume: torch.Tensor,      # [B, C, X, Y, Z] in the current ego frame
                velocity: torch.Tensor,    # [B, 2 or 3, X, Y, Z] m/s in the current ego frame
                T_cur_tgt: torch.Tensor,   # [B, 4, 4] target ego frame -> current ego frame
                dt_s: torch.Tensor,        # [B] seconds from the current to the target time
                grid_min, grid_max) -> torch.Tensor:
    """Backward warp to the target time and ego frame: for every target voxel centre q,
    p = T_cur_tgt q (into the current frame), then V_tgt(q) = V(p - v(p) dt), sampled trilinearly."""
    p = _source_points(volume, T_cur_tgt, grid_min, grid_max)
    v = sample_volume(velocity, p, grid_min, grid_max)                                     # [B,2|3,X,Y,Z]
    v = v.permute(0, 2, 3, 4, 1)
    if v.shape[-1] == 2:
        v = torch.cat([v, torch.zeros_like(v[..., :1])], -1)
    src = p - v * dt_s.to(volume.dtype)[:, None, None, None, None]
    return sample_volume(volume, src, grid_min, grid_max)
