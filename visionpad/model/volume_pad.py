"""The UniPAD-style pre-training arm (``decoder=volume``): the same encoder and volume as VisionPAD, an SDF/colour
field (``volume_field``) volume-rendered along rays instead of Gaussians splatted.

Training renders a sampled subset of pixels per camera (UniPAD: 512 rays per image; here whole 3x3 patches,
``rays // 9`` of them, so the photometric term's 3x3 SSIM exists at each patch centre); with LiDAR depth in the
batch (C+L) ``lidar_ratio`` of the patches are centred on pixels holding a LiDAR point, the rest uniform (UniPAD's
``point_ratio`` 0.5). Pixel positions come from torch's generator (saved with every checkpoint: resume is exact).
In eval mode every pixel is rendered (in chunks of rays) and the output has the Gaussian arm's keys (``color``,
``depth``, ``alpha``, ``expected_depth``, ``target``, ``K_render``), so evaluation, previews and ``render`` work
unchanged.

Training output (besides ``volume``, ``target``, ``K_render``, ``T_ref_cam``, ``adjacent``): ``rays`` = {``uv``
[B,V,P,9,2] int64 pixel (u, v) at render size (OpenCV centres), ``color`` [B,V,P,9,3], ``depth`` [B,V,P,9]
(accumulated, as the rasterizer's), ``alpha`` [B,V,P,9], ``target`` [B,V,P,9,3]}; with the velocity head,
``velocity`` and ``rays_warped`` = {``color``, ``target``} of patches of each camera's adjacent image rendered from
the warped volume (only the velocity head learns from it when ``warp_spec.isolated``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.func import functional_call

from visionpad.model.encoder import EncoderSpec, VolumeEncoder, resize_images
from visionpad.model.velocity_head import VelocityHead
from visionpad.model.visionpad import RenderSpec, WarpSpec, warp_to_adjacent
from visionpad.model.volume_field import VolumeField
from visionpad.render import expected_depth

PATCH = 3                                     # patch side: the photometric SSIM window
PATCH_OFFSETS = [(du, dv) for dv in (-1, 0, 1) for du in (-1, 0, 1)]  # row-major; index 4 is the centre
CENTRE = 4


@dataclass(frozen=True)
class FieldSpec:
    """The volume arm's settings (UniPAD's values by default; see ``volume_field``)."""

    rays: int = 512                   # pixels rendered per camera and frame in training (whole 3x3 patches)
    samples: int = 72                 # uniform section points per ray
    importance: int = 24              # importance samples per ray (from the coarse weights)
    channels: int = 32                # render_conv's output channels
    sdf_hidden: int = 16
    sdf_blocks: int = 5
    rgb_hidden: int = 16
    rgb_blocks: int = 3
    variance_init: float = 0.3        # NeuS inverse deviation exp(10 v) starts at exp(3)
    lidar_ratio: float = 0.5          # share of patches centred on LiDAR pixels when the batch has lidar_depth
    chunk: int = 4096                 # rays per field evaluation when every pixel is rendered (eval)


def pixel_rays(T_ref_cam: torch.Tensor, K: torch.Tensor, uv: torch.Tensor):
    """Rays (origins [..., 3], directions [..., 3] with camera z = 1) through pixels ``uv`` [..., 2] (OpenCV:
    integer coordinates are pixel centres) of one camera (T_ref_cam [4, 4], K [3, 3] at render size)."""
    u, v = uv[..., 0].to(K.dtype), uv[..., 1].to(K.dtype)
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    d_cam = torch.stack([x, y, torch.ones_like(x)], -1)
    d = d_cam @ T_ref_cam[:3, :3].T
    return T_ref_cam[:3, 3].expand_as(d), d


def patch_pixels(centres: torch.Tensor) -> torch.Tensor:  # [P, 2] -> [P, 9, 2]
    off = torch.tensor(PATCH_OFFSETS, dtype=centres.dtype, device=centres.device)
    return centres[:, None] + off


def sample_centres(n: int, W: int, H: int, lidar: torch.Tensor | None, lidar_ratio: float,
                   device) -> torch.Tensor:
    """[n, 2] patch centres (u, v), one pixel from every border; a ``lidar_ratio`` share on pixels where ``lidar``
    [H, W] > 0 when there are such pixels (drawn with replacement), the rest uniform."""
    n_lidar = 0
    if lidar is not None and lidar_ratio > 0:
        inner = lidar[1:H - 1, 1:W - 1] > 0
        idx = inner.flatten().nonzero()[:, 0]
        if len(idx):
            n_lidar = int(round(n * lidar_ratio))
            pick = idx[torch.randint(len(idx), (n_lidar,), device=device)]
            from_lidar = torch.stack([pick % (W - 2) + 1, pick // (W - 2) + 1], -1)
    u = torch.randint(1, W - 1, (n - n_lidar,), device=device)
    v = torch.randint(1, H - 1, (n - n_lidar,), device=device)
    c = torch.stack([u, v], -1)
    return torch.cat([from_lidar, c]) if n_lidar else c


def gather_pixels(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:  # [C, H, W], [..., 2] -> [..., C]
    return img[:, uv[..., 1], uv[..., 0]].movedim(0, -1)


class VolumePAD(VolumeEncoder):
    def __init__(self, encoder: EncoderSpec, field: FieldSpec, render: RenderSpec, warp: WarpSpec | None):
        super().__init__(encoder)  # the encoder's parameters first, as VisionPAD: the same seed, the same encoder
        self.field_spec, self.render_spec, self.warp_spec = field, render, warp
        f = field
        self.field = VolumeField(encoder.voxel_channels, encoder.grid_min, encoder.grid_max, f.channels, f.sdf_hidden,
                                 f.sdf_blocks, f.rgb_hidden, f.rgb_blocks, f.variance_init)
        self.velocity_head = VelocityHead(encoder.voxel_channels, warp.hidden) if warp is not None else None

    def _render(self, field, feat, T_ref_cam, K, uv):
        """(color [..., 3], depth [...], alpha [...]) at pixels ``uv`` [..., 2] of one camera, ``field`` the module
        (or its functional call) that renders."""
        o, d = pixel_rays(T_ref_cam, K, uv)
        shape = uv.shape[:-1]
        r = self.render_spec
        c, z, a = field(feat, o.reshape(-1, 3), d.reshape(-1, 3), r.near, r.far, self.field_spec.samples,
                        self.field_spec.importance)
        return c.reshape(*shape, 3), z.reshape(shape), a.reshape(shape)

    def _patches(self, B, V, lidar):
        W, H = self.render_spec.size
        P = max(1, self.field_spec.rays // (PATCH * PATCH))
        dev = self.field.variance.device
        return torch.stack([torch.stack([patch_pixels(sample_centres(
            P, W, H, None if lidar is None else lidar[b, v], self.field_spec.lidar_ratio, dev)) for v in range(V)])
            for b in range(B)])                                                         # [B,V,P,9,2]

    def forward(self, batch: dict, with_adjacent: bool = True) -> dict:
        size = self.render_spec.size
        T_global_ref = batch["T_global_ego"][:, 0]
        volume, T_ref_cam = self.encode_batch(batch)
        feat = self.field.features(volume)
        target, K_r = resize_images(batch["images"], batch["K"], size)
        out = {"volume": volume, "target": target, "K_render": K_r, "T_ref_cam": T_ref_cam}
        if not self.training:
            out.update(self.render_images(feat, T_ref_cam, K_r))
            return out
        B, V = target.shape[:2]
        uv = self._patches(B, V, batch.get("lidar_depth"))
        rays = [[self._render(self.field.render_rays, feat[b:b + 1], T_ref_cam[b, v], K_r[b, v], uv[b, v])
                 for v in range(V)] for b in range(B)]
        color, depth, alpha = (torch.stack([torch.stack([r[k] for r in row]) for row in rays]) for k in range(3))
        tgt = torch.stack([torch.stack([gather_pixels(target[b, v], uv[b, v]) for v in range(V)]) for b in range(B)])
        out["rays"] = {"uv": uv, "color": color, "depth": depth, "alpha": alpha, "target": tgt}
        if with_adjacent and "adjacent" in batch:
            out["adjacent"] = {o: dict(zip(("images", "K"), resize_images(a["images"], a["K"], size)))
                               for o, a in batch["adjacent"].items()}
            if self.velocity_head is not None and self.warp_spec.offset in batch["adjacent"]:
                out.update(self.warped_rays(volume, batch, T_global_ref, out["adjacent"][self.warp_spec.offset]))
        return out

    def warped_rays(self, volume, batch, T_global_ref, adj_r):
        """Patches of each camera's adjacent image rendered from the warped volume by the field, frozen (detached
        parameters) when ``warp_spec.isolated``."""
        w = warp_to_adjacent(self, volume, batch, T_global_ref)
        frozen = {**{n: p.detach() if w.isolated else p for n, p in self.field.named_parameters()},
                  **dict(self.field.named_buffers())}
        field = lambda op, *a: functional_call(self.field, frozen, (op, *a))  # noqa: E731
        feats = field("features", w.volumes)
        B, V = w.adj["T_global_ego"].shape[:2]
        uv = self._patches(B, V, None)
        colors = [[None] * V for _ in range(B)]
        G = len(w.groups)
        for b, gi, g, T_tgt_cam in w.cameras():
            for k, v in enumerate(g):
                colors[b][v] = self._render(lambda *a: field("render_rays", *a), feats[b * G + gi:b * G + gi + 1],
                                            T_tgt_cam[k], adj_r["K"][b, v], uv[b, v])[0]
        color = torch.stack([torch.stack(c) for c in colors])
        tgt = torch.stack([torch.stack([gather_pixels(adj_r["images"][b, v], uv[b, v]) for v in range(V)])
                           for b in range(B)])
        return {"velocity": w.velocity, "rays_warped": {"uv": uv, "color": color, "target": tgt}}

    @torch.no_grad()
    def render_images(self, feat, T_ref_cam, K_r) -> dict:
        """Every pixel of every camera (eval): the Gaussian arm's output keys."""
        W, H = self.render_spec.size
        B, V = T_ref_cam.shape[:2]
        vv, uu = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
        uv = torch.stack([uu, vv], -1).reshape(-1, 2).to(feat.device)
        cols, deps, alps = [], [], []
        for b in range(B):
            for v in range(V):
                parts = [self._render(self.field.render_rays, feat[b:b + 1], T_ref_cam[b, v], K_r[b, v],
                                      uv[i:i + self.field_spec.chunk]) for i in range(0, len(uv), self.field_spec.chunk)]
                cols.append(torch.cat([p[0] for p in parts]).reshape(H, W, 3).permute(2, 0, 1))
                deps.append(torch.cat([p[1] for p in parts]).reshape(1, H, W))
                alps.append(torch.cat([p[2] for p in parts]).reshape(1, H, W))
        color = torch.stack(cols).reshape(B, V, 3, H, W)
        depth = torch.stack(deps).reshape(B, V, 1, H, W)
        alpha = torch.stack(alps).reshape(B, V, 1, H, W)
        return {"color": color, "depth": depth, "alpha": alpha, "expected_depth": expected_depth(depth, alpha)}
