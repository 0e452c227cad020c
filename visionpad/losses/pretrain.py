"""The pre-training objective L = w_img L_img + w_vel L_vel + w_pc L_pc (each term switchable), plus the C+L LiDAR
depth term and the optional terms of :mod:`visionpad.losses.research`; plain settings in :class:`PretrainLossSpec`."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from kornia.losses import inverse_depth_smoothness_loss

from visionpad.losses.photometric import photometric_loss, photometric_patch_loss
from visionpad.render import expected_depth
from visionpad.losses.research import spatial_photometric_loss


@dataclass(frozen=True)
class PretrainLossSpec:
    w_img: float = 0.5               # L1 of the current frame's render
    w_vel: float = 1.0               # L1 of the warped volume's render vs the adjacent frame
    w_pc: float = 1.0                # Monodepth2 photometric consistency
    w_smooth: float = 0.0            # edge-aware smoothness of the mean-normalised disparity
    w_lidar_depth: float = 0.0       # C+L: rendered depth vs projected LiDAR points
    w_spatial: float = 0.0           # research: consistency between view neighbours of one frame
    w_vel_sparsity: float = 0.0      # research: mean |velocity|
    use_photometric: bool = True
    warp_offset: int = 1             # the adjacent frame of L_vel
    offsets: tuple = (-1, 1)         # the adjacent frames L_pc reprojects
    ssim_weight: float = 0.85
    pc_alpha_threshold: float = 0.5
    near: float = 0.1                # metres: rendered depth is clamped to [near, far] where it is reprojected
    far: float = 100.0

    def weights(self) -> dict:
        return {"img": self.w_img, "vel": self.w_vel, "pc": self.w_pc, "smooth": self.w_smooth,
                "spatial": self.w_spatial, "vel_sparsity": self.w_vel_sparsity, "lidar_depth": self.w_lidar_depth}


def lidar_depth_loss(batch: dict, out: dict, far: float) -> torch.Tensor:
    """C+L: mean |rendered depth - LiDAR depth| over the pixels that hold a projected point (``lidar_depth``
    [B,V,H,W] at render size, 0 = none: the dataset's ``LidarDepth`` field). The rendered depth composites the far
    plane behind the Gaussians, ``sum w z + (1 - alpha) far``: the normalised ``sum w z / sum w`` alone is matched
    just as well by fading every Gaussian out (alpha -> 0, measured: it drove opacity to zero within 40 steps), while
    this one only reaches a near point by covering the pixel. A batch without any point (sweep anchors have no
    LiDAR) contributes 0, with the graph kept."""
    target = batch["lidar_depth"].to(out["depth"].dtype).unsqueeze(2)                        # [B,V,1,H,W]
    hit = target > 0
    depth = out["depth"] + (1 - out["alpha"]).clamp_min(0) * far
    return ((depth - target).abs() * hit).sum() / hit.sum().clamp_min(1)


def patch_smoothness(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """kornia's ``inverse_depth_smoothness_loss`` over 3x3 patches: disparity [..., 9] and image [..., 9, 3]
    (row-major patches); the mean over every neighbouring pair inside a patch of |d disp| exp(-mean_c |d image|),
    across and down added."""
    d = disp.reshape(*disp.shape[:-1], 3, 3)
    img = image.reshape(*image.shape[:-2], 3, 3, image.shape[-1])
    dx, ix = (d[..., :, 1:] - d[..., :, :-1]).abs(), (img[..., :, 1:, :] - img[..., :, :-1, :]).abs().mean(-1)
    dy, iy = (d[..., 1:, :] - d[..., :-1, :]).abs(), (img[..., 1:, :, :] - img[..., :-1, :, :]).abs().mean(-1)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def ray_losses(spec: PretrainLossSpec, batch: dict, out: dict) -> dict:
    """The terms of the volume arm (``VolumePAD``, training output ``rays``): the Gaussian arm's terms on the pixels
    it renders (3x3 patches): image L1 over them, the warped render's L1 against the adjacent image at its patches,
    the photometric term at the patch centres (``photometric_patch_loss``), the LiDAR depth term at the patch
    pixels that hold a point, the edge-aware smoothness inside the patches (:func:`patch_smoothness`). ``w_spatial``
needs whole images (refused by the config)."""
    rays = out["rays"]
    terms = {"img": (rays["color"] - rays["target"]).abs().mean()}
    if "rays_warped" in out:
        w = out["rays_warped"]
        valid = batch["adjacent"][spec.warp_offset]["valid"].to(w["color"].dtype)          # [B,V]
        err = (w["color"] - w["target"]).abs().mean((2, 3, 4))
        terms["vel"] = (err * valid).sum() / valid.sum().clamp_min(1.0)
    if spec.w_vel_sparsity > 0 and "velocity" in out:
        terms["vel_sparsity"] = out["velocity"].abs().mean()
    uv = rays["uv"]
    B, V, P = uv.shape[:3]
    if spec.use_photometric and "adjacent" in out:
        offs = [o for o in spec.offsets if o in out["adjacent"]]
        src = torch.stack([out["adjacent"][o]["images"] for o in offs], 2).flatten(0, 1)      # [BV,S,3,H,W]
        K_src = torch.stack([out["adjacent"][o]["K"] for o in offs], 2).flatten(0, 1)
        T = torch.stack([batch["adjacent"][o]["T_camadj_cam"] for o in offs], 2).flatten(0, 1)
        valid = torch.stack([batch["adjacent"][o]["valid"] for o in offs], 2).flatten(0, 1)
        depth = expected_depth(rays["depth"], rays["alpha"]).clamp(spec.near, spec.far).flatten(0, 1)
        terms["pc"], _ = photometric_patch_loss(rays["target"].flatten(0, 1), uv.flatten(0, 1), src, depth,
                                                rays["alpha"][..., 4].flatten(0, 1), out["K_render"].flatten(0, 1),
                                                K_src, T, valid, spec.ssim_weight, spec.pc_alpha_threshold)
    if spec.w_smooth > 0:
        disp = 1.0 / expected_depth(rays["depth"], rays["alpha"]).clamp(spec.near, spec.far)       # [B,V,P,9]
        disp = disp / disp.mean((2, 3), keepdim=True)  # Monodepth2 normalises by the mean disparity (per image)
        terms["smooth"] = patch_smoothness(disp, rays["target"])
    if spec.w_lidar_depth > 0:
        lid = batch["lidar_depth"].to(rays["depth"].dtype)                                     # [B,V,H,W]
        b = torch.arange(B)[:, None, None, None]
        v = torch.arange(V)[None, :, None, None]
        target = lid[b, v, uv[..., 1], uv[..., 0]]                                              # [B,V,P,9]
        hit = target > 0
        depth = rays["depth"] + (1 - rays["alpha"]).clamp_min(0) * spec.far
        terms["lidar_depth"] = ((depth - target).abs() * hit).sum() / hit.sum().clamp_min(1)
    return terms


def pretrain_losses(spec: PretrainLossSpec, batch: dict, out: dict, diagnostics: dict | None = None) -> dict:
    """Scalar terms and the total. ``out`` is VisionPAD.forward's output, or VolumePAD's (``rays``: the
    volume arm's terms, :func:`ray_losses`), never modified; ``diagnostics``, when given, receives per-pixel maps for
    pictures: ``pc_error [B,V,1,H,W]``, the photometric residual."""
    if "rays" in out:
        terms = ray_losses(spec, batch, out)
        weights = spec.weights()
        return {"total": sum(weights[k] * v for k, v in terms.items() if weights[k] != 0), **terms}
    terms = {}
    terms["img"] = (out["color"] - out["target"]).abs().mean()
    if "warped_color" in out:
        adj = out["adjacent"][spec.warp_offset]
        valid = batch["adjacent"][spec.warp_offset]["valid"].to(out["warped_color"].dtype)   # [B,V]
        err = (out["warped_color"] - adj["images"]).abs().mean((2, 3, 4))
        terms["vel"] = (err * valid).sum() / valid.sum().clamp_min(1.0)
    if spec.w_vel_sparsity > 0 and "velocity" in out:
        terms["vel_sparsity"] = out["velocity"].abs().mean()
    if spec.use_photometric and "adjacent" in out:
        offs = [o for o in spec.offsets if o in out["adjacent"]]
        B, V = out["target"].shape[:2]
        src = torch.stack([out["adjacent"][o]["images"] for o in offs], 2).flatten(0, 1)      # [BV,S,3,H,W]
        K_src = torch.stack([out["adjacent"][o]["K"] for o in offs], 2).flatten(0, 1)
        T = torch.stack([batch["adjacent"][o]["T_camadj_cam"] for o in offs], 2).flatten(0, 1)
        valid = torch.stack([batch["adjacent"][o]["valid"] for o in offs], 2).flatten(0, 1)
        depth = out["expected_depth"].flatten(0, 1).clamp(spec.near, spec.far)
        terms["pc"], diag = photometric_loss(out["target"].flatten(0, 1), src, depth, out["alpha"].flatten(0, 1),
                                             out["K_render"].flatten(0, 1), K_src, T, valid, spec.ssim_weight,
                                             spec.pc_alpha_threshold)
        if diagnostics is not None:
            diagnostics["pc_error"] = diag["error"].reshape(B, V, *diag["error"].shape[1:])
    if spec.w_spatial > 0:
        terms["spatial"] = spatial_photometric_loss(out, spec.near, spec.far, spec.ssim_weight, spec.pc_alpha_threshold)
    if spec.w_smooth > 0:
        disp = 1.0 / out["expected_depth"].flatten(0, 1).clamp(spec.near, spec.far)
        disp = disp / disp.mean((2, 3), keepdim=True)  # Monodepth2 normalises by the mean disparity
        terms["smooth"] = inverse_depth_smoothness_loss(disp, out["target"].flatten(0, 1))
    if spec.w_lidar_depth > 0:
        terms["lidar_depth"] = lidar_depth_loss(batch, out, spec.far)
    weights = spec.weights()
    total = sum(weights[k] * v for k, v in terms.items() if weights[k] != 0)
    return {"total": total, **terms}
