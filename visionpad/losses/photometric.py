"""Monodepth2-style photometric consistency, built from kornia pieces.

For every target (current) pixel with rendered depth d: back-project with K (kornia
``depth_to_3d_v2``, integer pixel coordinates = pixel centres, as our K), move into the source
(adjacent) camera with ``T_src_tgt`` (``transform_points``), project (``project_points``) and
sample the source image bilinearly. Per-pixel loss ``a (1 - SSIM)/2 + (1 - a) L1`` with a 3x3
box-window SSIM (Monodepth2's, from ``kornia.filters.box_blur`` with reflect borders: kornia's own
``ssim`` uses a Gaussian window, which differs per pixel), minimum over sources, auto-masking with
the identity (unwarped) loss, and pixels with low rendered alpha or no valid projection masked.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.filters import box_blur
from kornia.geometry.camera.perspective import project_points, unproject_points
from kornia.geometry.conversions import normalize_pixel_coordinates
from kornia.geometry.depth import depth_to_3d_v2
from kornia.geometry.linalg import transform_points

from visionpad.precision import full_precision

SSIM_C1 = 0.01 ** 2  # Monodepth2's constants for images in [0, 1]
SSIM_C2 = 0.03 ** 2
MIN_PROJ_DEPTH = 1e-3  # points closer than this to the source camera are invalid projections


def _dssim(mu_x, mu_y, sxx, syy, sxy):
    """(1 - SSIM) / 2 from window means, variances and covariance, clamped to [0, 1]."""
    n = (2 * mu_x * mu_y + SSIM_C1) * (2 * sxy + SSIM_C2)
    d = (mu_x ** 2 + mu_y ** 2 + SSIM_C1) * (sxx + syy + SSIM_C2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def ssim_box3(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:  # [N, C, H, W] -> [N, C, H, W]
    mu_x = box_blur(x, (3, 3), border_type="reflect")
    mu_y = box_blur(y, (3, 3), border_type="reflect")
    sxx = box_blur(x * x, (3, 3), border_type="reflect") - mu_x ** 2
    syy = box_blur(y * y, (3, 3), border_type="reflect") - mu_y ** 2
    sxy = box_blur(x * y, (3, 3), border_type="reflect") - mu_x * mu_y
    return _dssim(mu_x, mu_y, sxx, syy, sxy)


def ssim_patch(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:  # [..., 9, C] 3x3 patches -> [..., C]
    """``ssim_box3`` at the centre of each 3x3 patch (its window is the patch)."""
    mu_x, mu_y = x.mean(-2), y.mean(-2)
    return _dssim(mu_x, mu_y, (x * x).mean(-2) - mu_x ** 2, (y * y).mean(-2) - mu_y ** 2,
                  (x * y).mean(-2) - mu_x * mu_y)


def photometric_error(pred: torch.Tensor, target: torch.Tensor, ssim_weight: float = 0.85) -> torch.Tensor:
    """[N, 3, H, W] pair -> [N, 1, H, W] per-pixel error."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    return ssim_weight * ssim_box3(pred, target).mean(1, keepdim=True) + (1 - ssim_weight) * l1


def reproject(source: torch.Tensor,     # [N, 3, H, W] source image
              depth: torch.Tensor,      # [N, 1, H, W] target-camera z depth
              K_tgt: torch.Tensor,      # [N, 3, 3] OpenCV convention, at H x W
              K_src: torch.Tensor,      # [N, 3, 3]
              T_src_tgt: torch.Tensor): # [N, 4, 4] target camera -> source camera
    """Source image resampled into the target view [N, 3, H, W] and validity [N, 1, H, W]."""
    N, _, H, W = source.shape
    pts = depth_to_3d_v2(depth[:, 0], K_tgt)                                   # [N, H, W, 3]
    pts = transform_points(T_src_tgt, pts.reshape(N, -1, 3))                    # [N, HW, 3]
    z = pts[..., 2:3]
    ok = z > MIN_PROJ_DEPTH
    uv = project_points(torch.where(ok, pts, torch.ones_like(pts)), K_src[:, None])  # [N, HW, 2]
    grid = normalize_pixel_coordinates(uv, H, W).reshape(N, H, W, 2)
    warped = F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=True)
    inside = (grid.abs() <= 1).all(-1, keepdim=True).reshape(N, H, W, 1) & ok.reshape(N, H, W, 1)
    return warped, inside.permute(0, 3, 1, 2)


def _select(reproj: list, ident: list, alpha: torch.Tensor, alpha_threshold: float, automask: bool, like):
    """Monodepth2's choice over sources: per pixel the minimum reprojection error, masked where no source projects,
    where the render's alpha is below the threshold, and (automask) where an unwarped source is at least as good.
    ``reproj`` / ``ident``: per source [N, 1, ...] errors (``big`` where invalid). Returns (loss, diagnostics)."""
    big = torch.finfo(like.dtype).max / 4
    best, _ = torch.cat(reproj, 1).min(1, keepdim=True)
    mask = (best < big) & (alpha >= alpha_threshold)
    identity_won = torch.zeros_like(mask)
    if automask:
        best_id, _ = torch.cat(ident, 1).min(1, keepdim=True)
        # ties go to the identity, as torch.min over Monodepth2's [identity, reprojection] order
        # (without its 1e-5 random noise, so the loss stays deterministic): static pixels give no signal
        identity_won = best_id <= best
        mask = mask & ~identity_won
    m = mask.to(like.dtype)
    loss = (best * m).sum() / m.sum().clamp_min(1.0)
    return loss, {"error": torch.where(mask, best, torch.zeros_like(best)), "mask": mask,
                  "identity_won": identity_won.float().mean()}


@full_precision
def photometric_loss(target: torch.Tensor,      # [N, 3, H, W] current image
                     sources: torch.Tensor,     # [N, S, 3, H, W] adjacent images
                     depth: torch.Tensor,       # [N, 1, H, W] rendered expected depth
                     alpha: torch.Tensor,       # [N, 1, H, W] rendered alpha
                     K_tgt: torch.Tensor,       # [N, 3, 3]
                     K_src: torch.Tensor,       # [N, S, 3, 3]
                     T_src_tgt: torch.Tensor,   # [N, S, 4, 4]
                     valid: torch.Tensor,       # [N, S] bool: the source frame exists
                     ssim_weight: float = 0.85, alpha_threshold: float = 0.5, automask: bool = True):
    """Scalar loss and diagnostics (per-pixel min error [N,1,H,W], mask, identity-won fraction)."""
    S = sources.shape[1]
    big = torch.finfo(target.dtype).max / 4
    reproj, ident = [], []
    for s in range(S):
        warped, inside = reproject(sources[:, s], depth, K_tgt, K_src[:, s], T_src_tgt[:, s])
        e = photometric_error(warped, target, ssim_weight)
        ok = inside & valid[:, s, None, None, None]
        reproj.append(torch.where(ok, e, torch.full_like(e, big)))
        ei = photometric_error(sources[:, s], target, ssim_weight)
        ident.append(torch.where(valid[:, s, None, None, None], ei, torch.full_like(ei, big)))
    return _select(reproj, ident, alpha, alpha_threshold, automask, target)


def sample_at(image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:  # [N, 3, H, W], [N, M, 2] -> [N, M, 3]
    """Bilinear samples at pixel positions (OpenCV centres), border-clamped as ``reproject``."""
    H, W = image.shape[-2:]
    grid = normalize_pixel_coordinates(uv, H, W)[:, :, None]                           # [N, M, 1, 2]
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)[..., 0].transpose(1, 2)


@full_precision
def photometric_patch_loss(target: torch.Tensor,     # [N, P, 9, 3] current image at 3x3 patches (row-major)
                           uv: torch.Tensor,         # [N, P, 9, 2] their pixel positions (render size)
                           sources: torch.Tensor,    # [N, S, 3, H, W] adjacent images
                           depth: torch.Tensor,      # [N, P, 9] rendered expected depth at the patches
                           alpha: torch.Tensor,      # [N, P] rendered alpha at the patch centres
                           K_tgt: torch.Tensor, K_src: torch.Tensor, T_src_tgt: torch.Tensor, valid: torch.Tensor,
                           ssim_weight: float = 0.85, alpha_threshold: float = 0.5, automask: bool = True):
    """:func:`photometric_loss` on the centres of rendered 3x3 patches (the volume arm renders only these): the
    same per-pixel error (3x3 SSIM over the patch, L1 at the centre), choice over sources and masks, so at an
    interior pixel it equals the full-image loss's error there. Diagnostics' ``error`` is [N, 1, P]."""
    N, P = uv.shape[:2]
    S = sources.shape[1]
    big = torch.finfo(target.dtype).max / 4
    flat_uv = uv.reshape(N, P * 9, 2).to(target.dtype)
    pts = unproject_points(flat_uv, depth.reshape(N, P * 9, 1), K_tgt[:, None])          # [N, P*9, 3]

    def error(src_px):                                                                   # [N, P*9, 3] -> [N, 1, P]
        x = src_px.reshape(N, P, 9, 3)
        l1 = (x[:, :, 4] - target[:, :, 4]).abs().mean(-1)
        return (ssim_weight * ssim_patch(x, target).mean(-1) + (1 - ssim_weight) * l1)[:, None]

    reproj, ident = [], []
    H, W = sources.shape[-2:]
    for s in range(S):
        p = transform_points(T_src_tgt[:, s], pts)
        z = p[..., 2:3]
        ok = z > MIN_PROJ_DEPTH
        proj = project_points(torch.where(ok, p, torch.ones_like(p)), K_src[:, s, None])  # [N, P*9, 2]
        inside = (normalize_pixel_coordinates(proj, H, W).abs() <= 1).all(-1) & ok[..., 0]
        centre_ok = inside.reshape(N, P, 9)[:, :, 4] & valid[:, s, None]
        e = error(sample_at(sources[:, s], proj))
        reproj.append(torch.where(centre_ok[:, None], e, torch.full_like(e, big)))
        ei = error(sample_at(sources[:, s], flat_uv))
        ident.append(torch.where(valid[:, s, None, None], ei, torch.full_like(ei, big)))
    return _select(reproj, ident, alpha[:, None], alpha_threshold, automask, target)
