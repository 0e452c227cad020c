"""EWA projection of 3D Gaussians (gsplat's math), as pure batched tensor functions."""

from __future__ import annotations


import torch

from visionpad.render.constants import ALPHA_THRESHOLD, EPS2D, FOV_CLAMP_MARGIN, QUAT_NORM_EPS


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:  # [..., 4] (w,x,y,z) -> [..., 3, 3]
    """Rotation matrices of (not necessarily normalised) quaternions; zero -> identity.

    Written out instead of kornia's conversion because that one normalises with a non-zero
    epsilon added to the norm and has no finite gradient at q = 0, which this module needs."""
    q = quats * torch.rsqrt((quats * quats).sum(-1, keepdim=True).clamp_min(QUAT_NORM_EPS))
    w, x, y, z = q.unbind(-1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1)
    return R.reshape(*quats.shape[:-1], 3, 3)


def covariance_3d(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:  # [M,4], [M,3] -> [M,3,3]
    """Sigma = (R S)(R S)^T."""
    M = quat_to_rotmat(quats) * scales[..., None, :]
    return M @ M.transpose(-1, -2)


def project_ewa(p_cam: torch.Tensor,    # [M, 3] Gaussian means in camera frame (z > near)
                cov_cam: torch.Tensor,  # [M, 3, 3] covariances in camera frame
                K: torch.Tensor,        # [M, 3, 3] rasterizer intrinsics (pixel i sampled at i+0.5)
                width: int, height: int):
    """Means2d [M, 2], 2D covariance with low-pass [M, 2, 2] and conic (a, b, c) [M, 3].

    conic is the inverse covariance [[a, b], [b, c]]; a pixel offset d has sigma = 0.5 d^T conic d.
    """
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    x, y, z = p_cam.unbind(-1)
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_xp = (width - cx) / fx + FOV_CLAMP_MARGIN * tan_fovx
    lim_xn = cx / fx + FOV_CLAMP_MARGIN * tan_fovx
    lim_yp = (height - cy) / fy + FOV_CLAMP_MARGIN * tan_fovy
    lim_yn = cy / fy + FOV_CLAMP_MARGIN * tan_fovy
    tx = z * torch.maximum(torch.minimum(x / z, lim_xp), -lim_xn)
    ty = z * torch.maximum(torch.minimum(y / z, lim_yp), -lim_yn)
    zero = torch.zeros_like(z)
    J = torch.stack([fx / z, zero, -fx * tx / (z * z), zero, fy / z, -fy * ty / (z * z)], -1).reshape(-1, 2, 3)
    cov2d = J @ cov_cam @ J.transpose(-1, -2)
    eye = torch.eye(2, dtype=cov2d.dtype, device=cov2d.device)
    cov2d = cov2d + EPS2D * eye
    a, b, c = cov2d[:, 0, 0], cov2d[:, 0, 1], cov2d[:, 1, 1]
    det = a * c - b * b  # >= EPS2D^2 > 0: the low-pass keeps it invertible
    conic = torch.stack([c / det, -b / det, a / det], -1)
    means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)
    return means2d, cov2d, conic


def extent_sigmas(opacities: torch.Tensor) -> torch.Tensor:
    """Opacity-aware extent in standard deviations: alpha = o*exp(-sigma) >= 1/255 only inside
    sigma <= ln(255 o), i.e. within sqrt(2 ln(255 o)) std along each axis (3.33 for o = 1).
    Not capped, so the bounding box is exact for any opacity."""
    return torch.sqrt(2.0 * torch.log(opacities.clamp_min(ALPHA_THRESHOLD) / ALPHA_THRESHOLD))
