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
from visionpad.model.backbone import ConvNeXt, Neck
from visionpad.model.view_transform import ViewTransform

ENCODER_PREFIXES = ("backbone.", "neck.", "view_transform.")
# Config fields that fix the encoder's parameters or the meaning of its volume
ENCODER_FIELDS = ("backbone_depths", "backbone_dims", "feat_channels", "feat_stride", "input_size", "grid_min",
                  "grid_max", "grid_dims", "voxel_channels", "vt_convs")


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


class VolumeEncoder(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.backbone = ConvNeXt(cfg.backbone_depths, cfg.backbone_dims, cfg.backbone_drop_path)
        self.neck = Neck(cfg.backbone_dims, cfg.feat_channels, cfg.feat_stride)
        self.view_transform = ViewTransform(cfg.feat_channels, cfg.voxel_channels, cfg.grid_min, cfg.grid_max,
                                            cfg.grid_dims, cfg.vt_convs)

    def encode(self, images, K, T_ref_cam, backbone_mask=None):
        """images [B,V,3,H,W] at input size -> volume [B,C,X,Y,Z]."""
        B, V = images.shape[:2]
        x = images.flatten(0, 1)
        if backbone_mask is not None:  # pre-training masking: backbone input only, never the targets
            x = x * backbone_mask.flatten(0, 1)
        feats = self.neck(self.backbone(x), x.shape[-2:])
        feats = feats.reshape(B, V, *feats.shape[1:])
        return self.view_transform(feats, self.cfg.feat_stride, T_ref_cam, K)

    def encode_batch(self, batch: dict):
        """A dataset batch -> (volume [B,C,X,Y,Z], T_ref_cam [B,V,4,4]). The backbone mask applies only
        in training mode."""
        Tg = batch["T_global_ego"]
        T_ref_cam = reference_poses(Tg, batch["T_ego_cam"], Tg[:, 0])
        img_in, K_in = resize_images(batch["images"], batch["K"], self.cfg.input_size)
        mask = batch.get("backbone_mask") if self.training else None
        if mask is not None:
            mask = F.interpolate(mask.flatten(0, 1), size=img_in.shape[-2:], mode="nearest").reshape(
                *img_in.shape[:2], 1, *img_in.shape[-2:])
        return self.encode(img_in, K_in, T_ref_cam, mask), T_ref_cam
