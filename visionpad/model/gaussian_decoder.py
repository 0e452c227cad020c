"""Anchor-based 3D Gaussian decoder: one Gaussian per voxel (or per_anchor of them), the paper's activations and
its Table 5 variants."""

from __future__ import annotations

import torch
import torch.nn as nn

from visionpad.geometry.voxels import voxel_centres

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
         1.445305721320277, -0.5900435899266435)
MAX_SH_DEGREE = 3


def eval_sh(deg: int, sh: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Colour from SH coefficients sh [..., (deg+1)^2, 3] and unit view directions dirs [..., 3]
    (Inria/gsplat real SH basis); returns SH + 0.5 clamped at 0, as the Inria rasterizer."""
    res = SH_C0 * sh[..., 0, :]
    if deg > 0:
        x, y, z = dirs[..., 0:1], dirs[..., 1:2], dirs[..., 2:3]
        res = res - SH_C1 * y * sh[..., 1, :] + SH_C1 * z * sh[..., 2, :] - SH_C1 * x * sh[..., 3, :]
        if deg > 1:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            res = (res + SH_C2[0] * xy * sh[..., 4, :] + SH_C2[1] * yz * sh[..., 5, :]
                   + SH_C2[2] * (2 * zz - xx - yy) * sh[..., 6, :] + SH_C2[3] * xz * sh[..., 7, :]
                   + SH_C2[4] * (xx - yy) * sh[..., 8, :])
            if deg > 2:
                res = (res + SH_C3[0] * y * (3 * xx - yy) * sh[..., 9, :] + SH_C3[1] * xy * z * sh[..., 10, :]
                       + SH_C3[2] * y * (4 * zz - xx - yy) * sh[..., 11, :]
                       + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[..., 12, :]
                       + SH_C3[4] * x * (4 * zz - xx - yy) * sh[..., 13, :] + SH_C3[5] * z * (xx - yy) * sh[..., 14, :]
                       + SH_C3[6] * x * (xx - 3 * yy) * sh[..., 15, :])
    return (res + 0.5).clamp_min(0.0)


QUAT_NORM_EPS = 1e-8  # a zero quaternion output normalises to zero instead of NaN


MEANS = ("offset", "absolute")       # gs_mean: the paper's offset from the anchor, or its Table 5 "absolute" row
SCALES = ("learnable", "fixed")      # gs_scale
ROTATIONS = ("learnable", "fixed")   # gs_rotation
MAX_PER_ANCHOR = 4                   # gs_per_anchor: the paper's Table 5 tries 1-4


def activate(raw: torch.Tensor,      # [..., N, 11+] raw decoder outputs
             centres: torch.Tensor,  # [N, 3] anchor (voxel) centres
             offset_scale: float, scale_min: float, scale_max: float, opacity_filter: bool = True,
             mean: str = "offset", grid_min=None, grid_max=None, fixed_scale=None, fixed_rotation: bool = False):
    """The paper's activations: means = centre + (sigmoid - 0.5) offset_scale, scales = min + (max - min)
    sigmoid, unit quaternions, opacity tanh (or sigmoid for the no-filter ablation). Colour is decoded by
    the caller (RGB or SH).

    The paper's Table 5 variants: ``mean="absolute"`` regresses the mean itself, grid_min + sigmoid x (grid_max -
    grid_min), anywhere in the grid, without the anchor's position; ``fixed_scale`` = one scale in metres for every
    axis of every Gaussian; ``fixed_rotation`` = the identity quaternion (wxyz) for every Gaussian. A fixed part
    ignores its raw outputs (they get no gradient)."""
    if mean == "offset":
        means = centres + (torch.sigmoid(raw[..., 0:3]) - 0.5) * offset_scale
    else:
        lo, hi = (torch.as_tensor(g, dtype=raw.dtype, device=raw.device) for g in (grid_min, grid_max))
        means = lo + torch.sigmoid(raw[..., 0:3]) * (hi - lo)
    if fixed_scale is None:
        scales = scale_min + (scale_max - scale_min) * torch.sigmoid(raw[..., 3:6])
    else:
        scales = torch.full_like(raw[..., 3:6], float(fixed_scale))
    if fixed_rotation:
        quats = torch.zeros_like(raw[..., 6:10])
        quats[..., 0] = 1.0
    else:
        q = raw[..., 6:10]
        quats = q / q.norm(dim=-1, keepdim=True).clamp_min(QUAT_NORM_EPS)
    opacities = torch.tanh(raw[..., 10]) if opacity_filter else torch.sigmoid(raw[..., 10])
    return means, scales, quats, opacities


class GaussianDecoder(nn.Module):
    """Per-voxel 2-layer MLP -> ``per_anchor`` Gaussians per voxel (the paper: 1), each with offset
    (sigmoid-0.5)*offset_scale, scale min+(max-min)*sigmoid, normalised quaternion, opacity tanh (dropped where
    <= 0 when ``opacity_filter``; plain sigmoid, all kept, for the no-filter ablation), colour (sigmoid RGB, or
    SH of ``sh_degree``). ``mean``, ``fixed_scale``, ``fixed_rotation``: the Table 5 variants (``activate``).
    Gaussian n * per_anchor + k is the k-th Gaussian of voxel n (voxel order of ``voxel_centres``)."""

    def __init__(self, channels, hidden, grid_min, grid_max, grid_dims, sh_degree=0, offset_scale=0.25,
                 scale_min=0.1, scale_max=0.5, opacity_filter=True, opacity_init_bias=0.2, per_anchor=1,
                 mean="offset", fixed_scale=None, fixed_rotation=False):
        super().__init__()
        if not 0 <= sh_degree <= MAX_SH_DEGREE:
            raise ValueError(f"sh_degree must be in 0..{MAX_SH_DEGREE}, got {sh_degree}")
        if not 1 <= per_anchor <= MAX_PER_ANCHOR:
            raise ValueError(f"per_anchor must be in 1..{MAX_PER_ANCHOR}, got {per_anchor}")
        if mean not in MEANS:
            raise ValueError(f"mean must be one of {MEANS}, got {mean!r}")
        self.sh_degree, self.offset_scale = sh_degree, offset_scale
        self.scale_min, self.scale_max, self.opacity_filter = scale_min, scale_max, opacity_filter
        self.per_anchor, self.mean, self.fixed_scale, self.fixed_rotation = per_anchor, mean, fixed_scale, fixed_rotation
        self.grid_min, self.grid_max = tuple(grid_min), tuple(grid_max)
        self.n_sh = (sh_degree + 1) ** 2
        self.n_params = 3 + 3 + 4 + 1 + 3 * self.n_sh  # per Gaussian
        self.mlp = nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, per_anchor * self.n_params))
        with torch.no_grad():
            bias = self.mlp[-1].bias.view(per_anchor, self.n_params)
            # tanh(bias) > 0: most Gaussians start visible instead of half of them being dropped
            bias[:, 10] = opacity_init_bias if opacity_filter else 0.0
            bias[:, 6] = 1.0  # quaternion starts near identity
        centres = voxel_centres(grid_min, grid_max, grid_dims).reshape(-1, 3)
        self.register_buffer("centres", centres.repeat_interleave(per_anchor, 0), persistent=False)  # [N*K, 3]

    def forward(self, volume: torch.Tensor) -> dict:  # [B, C, X, Y, Z] -> Gaussians with N = X*Y*Z*per_anchor
        B, C = volume.shape[:2]
        raw = self.mlp(volume.reshape(B, C, -1).transpose(1, 2))              # [B, X*Y*Z, K*P]
        raw = raw.reshape(B, -1, self.n_params)                               # [B, N, P]
        means, scales, quats, opacities = activate(raw, self.centres, self.offset_scale, self.scale_min,
                                                   self.scale_max, self.opacity_filter, self.mean, self.grid_min,
                                                   self.grid_max, self.fixed_scale, self.fixed_rotation)
        col = raw[..., 11:].reshape(B, -1, self.n_sh, 3)
        return {"means": means, "quats": quats, "scales": scales, "opacities": opacities,
                "colors": torch.sigmoid(col[..., 0, :]) if self.sh_degree == 0 else None,
                "sh": col if self.sh_degree > 0 else None}
