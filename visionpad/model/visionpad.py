"""VisionPAD assembly: a thin module over the pure functions of geometry/, render/ and the parts.

Frames: the volume lives in the *reference ego frame*, the ego pose of the current frame's first
camera, the reference camera (CAM_FRONT on nuScenes); every camera, any number of them, is placed in it through its
own ego pose (``T_ref_cam = inv(T_global_ego[0]) T_global_ego[v] T_ego_cam[v]``), because a rig's cameras fire
apart (nuScenes' six up to ~43 ms, Lyft's up to ~83 ms). Warped renders for camera v use the ego frame of that
camera's adjacent image.

Plain settings (``EncoderSpec``, :class:`DecoderSpec`, :class:`RenderSpec`, :class:`WarpSpec`); a config becomes
them in ``visionpad.train.build``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.func import functional_call

from visionpad.geometry.camera import K_opencv_to_raster
from visionpad.geometry.poses import invert_rigid
from visionpad.geometry.voxels import warp_volume
from visionpad.model.encoder import EncoderSpec, VolumeEncoder, reference_poses, resize_images
from visionpad.model.gaussian_decoder import GaussianDecoder, eval_sh
from visionpad.model.velocity_head import VelocityHead
from visionpad.render import expected_depth, rasterize

SH_DIRECTION_EPS = 1e-8  # metres: a Gaussian at the camera centre gets a finite (zero) view direction


@dataclass(frozen=True)
class DecoderSpec:
    """The Gaussian decoder's settings (``GaussianDecoder`` documents each activation)."""

    hidden: int = 64
    sh_degree: int = 0
    offset_scale: float = 0.25
    scale_min: float = 0.1
    scale_max: float = 0.5
    opacity_filter: bool = True       # tanh opacity, Gaussians <= 0 removed before rendering (paper)
    opacity_init_bias: float = 0.2
    per_anchor: int = 1               # Gaussians per voxel (paper: 1; its Table 5 tries 2-4)
    mean: str = "offset"              # offset | absolute (gaussian_decoder.MEANS)
    fixed_scale: float | None = None  # metres for every axis (gs_scale=fixed); None = learnable in [scale_min, scale_max]
    fixed_rotation: bool = False      # identity quaternion for every Gaussian (gs_rotation=fixed)


@dataclass(frozen=True)
class RenderSpec:
    size: tuple                       # (W, H) of every render
    near: float = 0.1
    far: float = 100.0
    tile_size: int = 4
    backend: str = "auto"             # visionpad.render.backends


@dataclass(frozen=True)
class WarpSpec:
    """The velocity head and the warp of the volume to an adjacent frame."""

    hidden: int = 32                  # velocity head width
    offset: int = 1                   # the adjacent frame rendered from the warped volume
    isolated: bool = True             # the paper: L_vel trains only the velocity head
    per_camera: bool = False          # one warp per camera to its own adjacent image's time and pose


class VisionPAD(VolumeEncoder):
    def __init__(self, encoder: EncoderSpec, decoder: DecoderSpec, render: RenderSpec, warp: WarpSpec | None):
        super().__init__(encoder)  # backbone, neck, view transform first: a fine-tune model's encoder with the same
        # seed starts from the same weights
        self.decoder_spec, self.render_spec, self.warp_spec = decoder, render, warp
        d = decoder
        self.decoder = GaussianDecoder(encoder.voxel_channels, d.hidden, encoder.grid_min, encoder.grid_max,
                                       encoder.grid_dims, d.sh_degree, d.offset_scale, d.scale_min, d.scale_max,
                                       d.opacity_filter, d.opacity_init_bias, d.per_anchor, d.mean,
                                       d.fixed_scale, d.fixed_rotation)
        self.velocity_head = VelocityHead(encoder.voxel_channels, warp.hidden) if warp is not None else None

    # ----------------------------------------------------------------- parts
    def rendered(self, gs: dict, b: int) -> torch.Tensor:
        """[N] bool: batch element b's Gaussians that reach the rasterizer (opacity > 0 with the opacity filter)."""
        o = gs["opacities"][b]
        return o > 0 if self.decoder_spec.opacity_filter else torch.ones_like(o, dtype=torch.bool)

    def render(self, gs: dict, b: int, viewmats: torch.Tensor, Ks: torch.Tensor):
        """Render batch element b's Gaussians into cameras viewmats [V,4,4], Ks [V,3,3] (OpenCV K at render
        size). Gaussians with opacity <= 0 are removed here, so they never reach the rasterizer."""
        r = self.render_spec
        W, H = r.size
        keep = self.rendered(gs, b)
        o = gs["opacities"][b]
        means, quats, scales, o = gs["means"][b][keep], gs["quats"][b][keep], gs["scales"][b][keep], o[keep]
        Kr = K_opencv_to_raster(Ks)
        kw = dict(near=r.near, far=r.far, tile_size=r.tile_size, backend=r.backend)
        if gs["colors"] is not None:
            return rasterize(means, quats, scales, o, gs["colors"][b][keep], viewmats, Kr, W, H, **kw)
        outs = []
        for v in range(viewmats.shape[0]):  # view-dependent colour: one camera at a time
            centre = invert_rigid(viewmats[v])[:3, 3]
            d = means - centre
            col = eval_sh(self.decoder_spec.sh_degree, gs["sh"][b][keep],
                          d / d.norm(dim=-1, keepdim=True).clamp_min(SH_DIRECTION_EPS))
            outs.append(rasterize(means, quats, scales, o, col, viewmats[v:v + 1], Kr[v:v + 1], W, H, **kw))
        return type(outs[0])(*(torch.cat(x, 0) for x in zip(*outs)))

    # ----------------------------------------------------------------- forward
    def forward(self, batch: dict, with_adjacent: bool = True) -> dict:
        size = self.render_spec.size
        T_global_ref = batch["T_global_ego"][:, 0]
        volume, T_ref_cam = self.encode_batch(batch)
        gs = self.decoder(volume)
        target, K_r = resize_images(batch["images"], batch["K"], size)
        view_r = invert_rigid(T_ref_cam)
        B = volume.shape[0]
        renders = [self.render(gs, b, view_r[b], K_r[b]) for b in range(B)]
        color = torch.stack([r.color for r in renders]).permute(0, 1, 4, 2, 3)   # [B,V,3,H,W]
        depth = torch.stack([r.depth for r in renders]).permute(0, 1, 4, 2, 3)   # [B,V,1,H,W] accumulated
        alpha = torch.stack([r.alpha for r in renders]).permute(0, 1, 4, 2, 3)
        out = {"volume": volume, "gaussians": gs, "color": color, "depth": depth, "alpha": alpha,
               "expected_depth": expected_depth(depth, alpha), "target": target, "K_render": K_r,
               "T_ref_cam": T_ref_cam}
        if with_adjacent and "adjacent" in batch:
            out["adjacent"] = {o: dict(zip(("images", "K"), resize_images(a["images"], a["K"], size)))
                               for o, a in batch["adjacent"].items()}
            warp = self.warp_spec
            if self.velocity_head is not None and warp.offset in batch["adjacent"]:
                out.update(self.warped_renders(volume, batch, T_global_ref, out["adjacent"][warp.offset]["K"]))
        return out

    def warped_renders(self, volume, batch, T_global_ref, K_adj_r):
        """Velocity -> per-camera backward warp -> decoder (frozen for this path) -> render camera v of the
        adjacent frame. Only the velocity head receives gradients from what this returns, unless
        ``warp_spec.isolated`` is False (the public code's behaviour)."""
        w = warp_to_adjacent(self, volume, batch, T_global_ref)
        frozen = {**{n: p.detach() if w.isolated else p for n, p in self.decoder.named_parameters()},
                  **dict(self.decoder.named_buffers())}
        gs = functional_call(self.decoder, frozen, (w.volumes,))
        B, V = w.adj["T_global_ego"].shape[:2]
        colors = [[None] * V for _ in range(B)]
        for b, gi, g, T_tgt_cam in w.cameras():
            rendered = self.render(gs, b * len(w.groups) + gi, invert_rigid(T_tgt_cam), K_adj_r[b, g]).color
            for k, v in enumerate(g):
                colors[b][v] = rendered[k]
        warped_color = torch.stack([torch.stack(c) for c in colors]).permute(0, 1, 4, 2, 3)  # [B,V,3,H,W]
        return {"velocity": w.velocity, "warped_color": warped_color}


@dataclass
class Warped:
    """The volume warped to the adjacent frame ``warp_spec.offset`` (:func:`warp_to_adjacent`)."""

    velocity: torch.Tensor     # [B, 2, X, Y, Z]
    volumes: torch.Tensor      # [B*G, C, X, Y, Z]: batch element b's warp to camera group g at b*G + g
    groups: list               # G lists of cameras sharing one target frame
    T_global_tgt: torch.Tensor  # [B, G, 4, 4] each group's target ego pose
    adj: dict                  # the batch's adjacent frame
    isolated: bool

    def cameras(self):
        """(b, g, cameras of group g, T_tgt_cam [len(g), 4, 4]) for every batch element and group."""
        B = self.T_global_tgt.shape[0]
        for b in range(B):
            for gi, g in enumerate(self.groups):
                T = reference_poses(self.adj["T_global_ego"][b:b + 1, g], self.adj["T_ego_cam"][b:b + 1, g],
                                    self.T_global_tgt[b:b + 1, gi])[0]
                yield b, gi, g, T


def warp_to_adjacent(model, volume, batch, T_global_ref) -> Warped:
    """The velocity head's per-voxel velocity and the backward warp of the volume to each camera group's adjacent
    ego frame and time (both pre-training arms render from it). With ``warp_spec.isolated`` the volume is detached:
    the warp loss reaches the velocity head only."""
    warp, grid = model.warp_spec, model.spec
    adj = batch["adjacent"][warp.offset]
    iso = warp.isolated
    vol = volume.detach() if iso else volume
    velocity = model.velocity_head(vol)                                  # [B,2,X,Y,Z]
    V = adj["T_global_ego"].shape[1]
    # Target frames: each camera's own adjacent image (its ego pose and time: V warps), or one warp to the
    # first camera's adjacent image with every camera placed in that frame through its own ego pose.
    groups = [[v] for v in range(V)] if warp.per_camera else [list(range(V))]
    G, first = len(groups), [g[0] for g in groups]
    Tg_tgt = adj["T_global_ego"][:, first]                                          # [B,G,4,4]
    T_ref_tgt = (invert_rigid(T_global_ref.double())[:, None] @ Tg_tgt.double()).float()
    dt = (adj["timestamp_us"][:, first] - batch["timestamp_us"][:, :1]).double().div(1e6).float()  # [B,G]
    warped = warp_volume(vol.repeat_interleave(G, 0), velocity.repeat_interleave(G, 0), T_ref_tgt.flatten(0, 1),
                         dt.flatten(), grid.grid_min, grid.grid_max)                # [B*G,C,X,Y,Z]
    return Warped(velocity, warped, groups, Tg_tgt, adj, iso)
