"""The encoder shared by pre-training and every downstream task: image backbone -> neck -> view
transform -> volume V [B, C, X, Y, Z] in the reference ego frame (the ego pose of the current
CAM_FRONT image; each camera is placed in it through its own ego pose).

Subclasses keep the encoder's parameters at the top level (``backbone.*``, ``neck.*``,
``view_transform.*``), so a pre-training checkpoint's encoder loads into a fine-tune model by name.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from visionpad.config import Config
from visionpad.geometry.camera import scale_K
from visionpad.geometry.poses import invert_rigid
from visionpad.geometry.voxels import ego_warp_volume
from visionpad.model.backbone import ConvNeXt, Neck
from visionpad.model.view_transform import ViewTransform

ENCODER_PREFIXES = ("backbone.", "neck.", "view_transform.", "history_fusion.")
# Config fields that fix the encoder's parameters or the meaning of its volume
ENCODER_FIELDS = ("backbone_depths", "backbone_dims", "feat_channels", "feat_stride", "input_size", "grid_min",
                  "grid_max", "grid_dims", "voxel_channels", "vt_convs", "input_frames", "input_frame_stride")
SWEEP_HZ = 12.0  # the time channel of the history fusion counts camera-sweep periods (UVTR's cam_sweep_feq)


def resize_images(images: torch.Tensor, K: torch.Tensor, size):  # [B,V,3,H,W], [B,V,3,3], (W, H)
    """Resize with pixel-area semantics (align_corners=False) and the matching K (scale_K)."""
    B, V, C, H0, W0 = images.shape
    W, H = size
    if (W, H) == (W0, H0):
        return images, K
    out = F.interpolate(images.reshape(B * V, C, H0, W0), size=(H, W), mode="bilinear", align_corners=False,
                        antialias=True).reshape(B, V, C, H, W)
    return out, scale_K(K, W / W0, H / H0)


def reference_poses(T_global_ego: torch.Tensor, T_ego_cam: torch.Tensor, T_global_ref: torch.Tensor):
    """T_ref_cam [B,V,4,4] (float32) from per-image poses, composed in float64."""
    T = invert_rigid(T_global_ref.double())[:, None] @ T_global_ego.double() @ T_ego_cam.double()
    return T.float()


class HistoryFusion(nn.Module):
    """UVTR's camera-sweep fusion ("sweep_cat_with_time"): the frames' volumes, all in the current reference
    frame, each with a constant channel of its time offset, concatenated and mixed by a 1x1x1 convolution back to
    C channels. Initialised to pass the current frame's volume through unchanged (identity on its channels, zero
    elsewhere), so an N-frame model starts as the one-frame model and learns what history adds."""

    def __init__(self, channels: int, frames: int):
        super().__init__()
        self.frames = frames
        self.mix = nn.Conv3d(frames * (channels + 1), channels, 1)
        with torch.no_grad():
            self.mix.weight.zero_()
            self.mix.bias.zero_()
            self.mix.weight[:, :channels, 0, 0, 0] = torch.eye(channels)

    def forward(self, volumes: list, dt: torch.Tensor) -> torch.Tensor:  # N x [B,C,X,Y,Z], dt [B,N] sweep periods
        parts = []
        for n, v in enumerate(volumes):
            parts += [v, dt[:, n].to(v.dtype)[:, None, None, None, None].expand(-1, 1, *v.shape[2:])]
        return self.mix(torch.cat(parts, 1))


class VolumeEncoder(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.backbone = ConvNeXt(cfg.backbone_depths, cfg.backbone_dims, cfg.backbone_drop_path)
        self.neck = Neck(cfg.backbone_dims, cfg.feat_channels, cfg.feat_stride)
        self.view_transform = ViewTransform(cfg.feat_channels, cfg.voxel_channels, cfg.grid_min, cfg.grid_max,
                                            cfg.grid_dims, cfg.vt_convs)
        self.history_fusion = HistoryFusion(cfg.voxel_channels, cfg.input_frames) if cfg.input_frames > 1 else None

    def encode(self, images, K, T_ref_cam, backbone_mask=None):
        """images [B,V,3,H,W] at input size -> volume [B,C,X,Y,Z]."""
        B, V = images.shape[:2]
        x = images.flatten(0, 1)
        if backbone_mask is not None:  # pre-training masking: backbone input only, never the targets
            x = x * backbone_mask.flatten(0, 1)
        feats = self.neck(self.backbone(x), x.shape[-2:])
        feats = feats.reshape(B, V, *feats.shape[1:])
        return self.view_transform(feats, self.cfg.feat_stride, T_ref_cam, K)

    def encode_frame(self, frame: dict, mask=None):
        """One frame's six images (a batch, or one of its ``history[k]``) -> (volume [B,C,X,Y,Z] in that frame's
        own reference ego frame, T_ref_cam [B,V,4,4])."""
        Tg = frame["T_global_ego"]
        T_ref_cam = reference_poses(Tg, frame["T_ego_cam"], Tg[:, 0])
        img_in, K_in = resize_images(frame["images"], frame["K"], self.cfg.input_size)
        if mask is not None:
            mask = F.interpolate(mask.flatten(0, 1), size=img_in.shape[-2:], mode="nearest").reshape(
                *img_in.shape[:2], 1, *img_in.shape[-2:])
        return self.encode(img_in, K_in, T_ref_cam, mask), T_ref_cam

    def encode_batch(self, batch: dict):
        """A dataset batch -> (volume [B,C,X,Y,Z], T_ref_cam [B,V,4,4]). The backbone mask applies only
        in training mode (to the current frame). With ``input_frames`` > 1 every historical frame is encoded in
        its own reference frame by the same backbone and view transform, warped into the current one with the
        exact relative ego pose (``ego_warp_volume``) and fused (``HistoryFusion``)."""
        volume, T_ref_cam = self.encode_frame(batch, batch.get("backbone_mask") if self.training else None)
        if self.history_fusion is None:
            return volume, T_ref_cam
        cfg = self.cfg
        Tg_ref = batch["T_global_ego"][:, 0].double()
        vols, dts = [volume], [torch.zeros(volume.shape[0], device=volume.device)]
        for k in cfg.history_offsets():
            h = batch["history"][-k]
            vol_h, _ = self.encode_frame(h)
            T_h_ref = (invert_rigid(h["T_global_ego"][:, 0].double()) @ Tg_ref).float()   # current ref -> its ref
            vols.append(ego_warp_volume(vol_h, T_h_ref, cfg.grid_min, cfg.grid_max))
            dts.append(h["dt_s"][:, 0].float())
        return self.history_fusion(vols, torch.stack(dts, 1) * SWEEP_HZ), T_ref_cam
