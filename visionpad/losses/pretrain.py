"""The pre-training objective L = w_img L_img + w_vel L_vel + w_pc L_pc (each term switchable)."""

from __future__ import annotations

import torch
from kornia.losses import inverse_depth_smoothness_loss

from visionpad.config import Config
from visionpad.geometry.camera import nearest_view_neighbours
from visionpad.geometry.poses import invert_rigid
from visionpad.losses.photometric import photometric_loss


def spatial_photometric_loss(cfg: Config, out: dict) -> torch.Tensor:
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
    depth = out["expected_depth"].flatten(0, 1).clamp(cfg.near, cfg.far)
    loss, _ = photometric_loss(out["target"].flatten(0, 1), src, depth, out["alpha"].flatten(0, 1),
                               out["K_render"].flatten(0, 1), K_src, T_src_tgt, valid, cfg.ssim_weight,
                               cfg.pc_alpha_threshold, automask=False)
    return loss


def lidar_depth_loss(cfg: Config, batch: dict, out: dict) -> torch.Tensor:
    """C+L: mean |rendered depth - LiDAR depth| over the pixels that hold a projected point (``lidar_depth``
    [B,V,H,W] at render size, 0 = none: the dataset's ``lidar_depth_size``). The rendered depth composites the far
    plane behind the Gaussians, ``sum w z + (1 - alpha) far``: the normalised ``sum w z / sum w`` alone is matched
    just as well by fading every Gaussian out (alpha -> 0, measured: it drove opacity to zero within 40 steps), while
    this one only reaches a near point by covering the pixel. A batch without any point (sweep anchors have no
    LiDAR) contributes 0, with the graph kept."""
    target = batch["lidar_depth"].to(out["depth"].dtype).unsqueeze(2)                        # [B,V,1,H,W]
    hit = target > 0
    depth = out["depth"] + (1 - out["alpha"]).clamp_min(0) * cfg.far
    return ((depth - target).abs() * hit).sum() / hit.sum().clamp_min(1)


def pretrain_losses(cfg: Config, batch: dict, out: dict, diagnostics: dict | None = None) -> dict:
    """Scalar terms and the total. ``out`` is VisionPAD.forward's output (never modified); ``diagnostics``, when
    given, receives per-pixel maps for pictures: ``pc_error [B,V,1,H,W]``, the photometric residual."""
    terms = {}
    terms["img"] = (out["color"] - out["target"]).abs().mean()
    if "warped_color" in out:
        adj = out["adjacent"][cfg.warp_offset]
        valid = batch["adjacent"][cfg.warp_offset]["valid"].to(out["warped_color"].dtype)   # [B,V]
        err = (out["warped_color"] - adj["images"]).abs().mean((2, 3, 4))
        terms["vel"] = (err * valid).sum() / valid.sum().clamp_min(1.0)
    if cfg.w_vel_sparsity > 0 and "velocity" in out:
        terms["vel_sparsity"] = out["velocity"].abs().mean()
    if cfg.use_photometric and "adjacent" in out:
        offs = [o for o in cfg.offsets if o in out["adjacent"]]
        B, V = out["target"].shape[:2]
        src = torch.stack([out["adjacent"][o]["images"] for o in offs], 2).flatten(0, 1)      # [BV,S,3,H,W]
        K_src = torch.stack([out["adjacent"][o]["K"] for o in offs], 2).flatten(0, 1)
        T = torch.stack([batch["adjacent"][o]["T_camadj_cam"] for o in offs], 2).flatten(0, 1)
        valid = torch.stack([batch["adjacent"][o]["valid"] for o in offs], 2).flatten(0, 1)
        depth = out["expected_depth"].flatten(0, 1).clamp(cfg.near, cfg.far)
        terms["pc"], diag = photometric_loss(out["target"].flatten(0, 1), src, depth, out["alpha"].flatten(0, 1),
                                             out["K_render"].flatten(0, 1), K_src, T, valid, cfg.ssim_weight,
                                             cfg.pc_alpha_threshold)
        if diagnostics is not None:
            diagnostics["pc_error"] = diag["error"].reshape(B, V, *diag["error"].shape[1:])
    if cfg.w_spatial > 0:
        terms["spatial"] = spatial_photometric_loss(cfg, out)
    if cfg.w_smooth > 0:
        disp = 1.0 / out["expected_depth"].flatten(0, 1).clamp(cfg.near, cfg.far)
        disp = disp / disp.mean((2, 3), keepdim=True)  # Monodepth2 normalises by the mean disparity
        terms["smooth"] = inverse_depth_smoothness_loss(disp, out["target"].flatten(0, 1))
    if cfg.w_lidar_depth > 0:
        terms["lidar_depth"] = lidar_depth_loss(cfg, batch, out)
    weights = {"img": cfg.w_img, "vel": cfg.w_vel, "pc": cfg.w_pc, "smooth": cfg.w_smooth, "spatial": cfg.w_spatial,
               "vel_sparsity": cfg.w_vel_sparsity, "lidar_depth": cfg.w_lidar_depth}
    total = sum(weights[k] * v for k, v in terms.items() if weights[k] != 0)
    return {"total": total, **terms}
