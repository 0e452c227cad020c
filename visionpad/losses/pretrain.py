"""The pre-training objective L = w_img L_img + w_vel L_vel + w_pc L_pc (each term switchable)."""

from __future__ import annotations

import torch
from kornia.losses import inverse_depth_smoothness_loss

from visionpad.config import Config
from visionpad.losses.photometric import photometric_loss


def pretrain_losses(cfg: Config, batch: dict, out: dict) -> dict:
    """Scalar terms and the total. ``out`` is VisionPAD.forward's output."""
    terms = {}
    terms["img"] = (out["color"] - out["target"]).abs().mean()
    if "warped_color" in out:
        adj = out["adjacent"][cfg.warp_offset]
        valid = batch["adjacent"][cfg.warp_offset]["valid"].to(out["warped_color"].dtype)   # [B,V]
        err = (out["warped_color"] - adj["images"]).abs().mean((2, 3, 4))
        terms["vel"] = (err * valid).sum() / valid.sum().clamp_min(1.0)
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
        out["pc_error"] = diag["error"].reshape(B, V, *diag["error"].shape[1:])
    if cfg.w_smooth > 0:
        disp = 1.0 / out["expected_depth"].flatten(0, 1).clamp(cfg.near, cfg.far)
        disp = disp / disp.mean((2, 3), keepdim=True)  # Monodepth2 normalises by the mean disparity
        terms["smooth"] = inverse_depth_smoothness_loss(disp, out["target"].flatten(0, 1))
    weights = {"img": cfg.w_img, "vel": cfg.w_vel, "pc": cfg.w_pc, "smooth": cfg.w_smooth}
    total = sum(weights[k] * v for k, v in terms.items() if weights[k] != 0)
    return {"total": total, **terms}
