"""The encoder shared by pre-training and every downstream task: image backbone -> neck -> view
transform -> volume V [B, C, X, Y, Z] in the reference ego frame (the ego pose of the current image of the
reference camera, CAM_FRONT on nuScenes; each camera, any number of them, is placed in it through its own ego pose).

Subclasses keep the encoder's parameters at the top level (``backbone.*``, ``neck.*``,
``view_transform.*``), so a pre-training checkpoint's encoder loads into a fine-tune model by name. The encoder
takes its plain settings (:class:`EncoderSpec`); ``visionpad.train.build`` makes them from a config.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from visionpad.geometry.camera import scale_K
from visionpad.geometry.poses import invert_rigid
from visionpad.geometry.voxels import ego_warp_volume
from visionpad.model.backbone import ConvNeXt, Neck
from visionpad.model.view_transform import ViewTransform

ENCODER_PREFIXES = ("backbone.", "neck.", "view_transform.", "history_fusion.")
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


@dataclass(frozen=True)
class EncoderSpec:
    """Everything that fixes the encoder's parameters and the meaning of its volume (and the backbone's stochastic
    depth rate)."""

    backbone_depths: tuple            # ConvNeXt blocks per stage
    backbone_dims: tuple              # ConvNeXt channels per stage
    feat_channels: int                # neck output channels
    feat_stride: int                  # input pixels per feature-map cell
    input_size: tuple                 # (W, H) the backbone sees
    grid_min: tuple                   # (x, y, z) metres, reference ego frame
    grid_max: tuple
    grid_dims: tuple                  # (X, Y, Z)
    voxel_channels: int               # C of the volume
    vt_convs: int = 2                 # 3D convolutions of the view transform
    history: tuple = ()               # camera sweeps back of each historical input frame (empty: one frame)
    backbone_drop_path: float = 0.0


class VolumeEncoder(nn.Module):
    def __init__(self, spec: EncoderSpec):
        super().__init__()
        self.spec = spec
        self.backbone = ConvNeXt(spec.backbone_depths, spec.backbone_dims, spec.backbone_drop_path)
        self.neck = Neck(spec.backbone_dims, spec.feat_channels, spec.feat_stride)
        self.view_transform = ViewTransform(spec.feat_channels, spec.voxel_channels, spec.grid_min, spec.grid_max,
                                            spec.grid_dims, spec.vt_convs)
        self.history_fusion = HistoryFusion(spec.voxel_channels, len(spec.history) + 1) if spec.history else None

    def encode(self, images, K, T_ref_cam, backbone_mask=None):
        """images [B,V,3,H,W] at input size -> volume [B,C,X,Y,Z]."""
        B, V = images.shape[:2]
        x = images.flatten(0, 1)
        if backbone_mask is not None:  # pre-training masking: backbone input only, never the targets
            x = x * backbone_mask.flatten(0, 1)
        feats = self.neck(self.backbone(x), x.shape[-2:])
        feats = feats.reshape(B, V, *feats.shape[1:])
        return self.view_transform(feats, self.spec.feat_stride, T_ref_cam, K)

    def encode_frame(self, frame: dict, mask=None):
        """One frame's six images (a batch, or one of its ``history[k]``) -> (volume [B,C,X,Y,Z] in that frame's
        own reference ego frame, T_ref_cam [B,V,4,4])."""
        Tg = frame["T_global_ego"]
        T_ref_cam = reference_poses(Tg, frame["T_ego_cam"], Tg[:, 0])
        img_in, K_in = resize_images(frame["images"], frame["K"], self.spec.input_size)
        if mask is not None:
            mask = F.interpolate(mask.flatten(0, 1), size=img_in.shape[-2:], mode="nearest").reshape(
                *img_in.shape[:2], 1, *img_in.shape[-2:])
        return self.encode(img_in, K_in, T_ref_cam, mask), T_ref_cam

    def encode_batch(self, batch: dict):
        """A dataset batch -> (volume [B,C,X,Y,Z], T_ref_cam [B,V,4,4]). The backbone mask applies only
        in training mode (to the current frame). With historical input frames (``spec.history``) every one is encoded in
        its own reference frame by the same backbone and view transform, warped into the current one with the
        exact relative ego pose (``ego_warp_volume``) and fused (``HistoryFusion``)."""
        volume, T_ref_cam = self.encode_frame(batch, batch.get("backbone_mask") if self.training else None)
        if self.history_fusion is None:
            return volume, T_ref_cam
        spec = self.spec
        Tg_ref = batch["T_global_ego"][:, 0].double()
        vols, dts = [volume], [torch.zeros(volume.shape[0], device=volume.device)]
        for k in spec.history:
            h = batch["history"][-k]
            vol_h, _ = self.encode_frame(h)
            T_h_ref = (invert_rigid(h["T_global_ego"][:, 0].double()) @ Tg_ref).float()   # current ref -> its ref
            vols.append(ego_warp_volume(vol_h, T_h_ref, spec.grid_min, spec.grid_max))
            dts.append(h["dt_s"][:, 0].float())
        return self.history_fusion(vols, torch.stack(dts, 1) * SWEEP_HZ), T_ref_cam
