"""Research terms that are NOT in the paper (off by default; config keys ``w_spatial``, ``w_vel_sparsity``). Both
were measured on the synthetic world without a gain (benchmarks/results/archive-world-1.md, "Studies"); they stay for users who
study them at other scales."""

from __future__ import annotations

import torch

from visionpad.geometry.camera import nearest_view_neighbours
from visionpad.geometry.poses import invert_rigid
from visionpad.losses.photometric import photometric_loss


def spatial_photometric_loss(out: dict, near: float, far: float, ssim_weight: float,
                             alpha_threshold: float) -> torch.Tensor:
    """Each camera's rendered depth reprojects its two view neighbours of the same frame into it (min
    over them, no auto-masking: the cameras differ in place, not in time); only pixels that land in
    a neighbour's image count. Cameras are placed by their own ego poses (``T_ref_cam``), so the
    static world is consistent; objects move only over the trigger offset of two cameras (~8-16 ms)."""
    B, V = out["target"].shape[:2]
    T = out["T_ref_cam"]                                                                  # [B,V,4,4]
    nb = torch.stack([nearest_view_neighbours(T[b]) for b in range(B)])                  # [B,V,2]
    bi = torch.arange(B, device=nb.device)[:, None, None]
    src = out["target"][bi, nb].flatten(0, 1)                                             # [BV,2,3,H,W]
    K_src = out["K_render"][bi, nb].flatten(0, 1)
    T_src_tgt = (invert_rigid(T[bi, nb]) @ T[:, :, None]).flatten(0, 1)                 # [BV,2,4,4]
    valid = torch.ones(B * V, nb.shape[-1], dtype=torch.bool, device=nb.device)
    depth = out["expected_depth"].flatten(0, 1).clamp(near, far)
    loss, _ = photometric_loss(out["target"].flatten(0, 1), src, depth, out["alpha"].flatten(0, 1),
                               out["K_render"].flatten(0, 1), K_src, T_src_tgt, valid, ssim_weight,
                               alpha_threshold, automask=False)
    return loss
