"""The UniPAD-style field of the ``decoder=volume`` arm: from the voxel volume, an SDF and a colour at any point,
rendered along rays by ``visionpad.render.volume``.

UniPAD's recipe (its camera pre-training config, Nightmare-n/UniPAD): a 1x1x1 ``render_conv`` to 32 channels, the
features trilinearly sampled at each point, an SDF decoder of 5 blocks (width 16) and an RGB decoder of 3 blocks,
each block taking the point's features again (``FeatureMLP``), Softplus(beta=100) in the SDF decoder, ReLU and a
sigmoid in the RGB decoder, NeuS's opacity with a learnable inverse deviation ``exp(10 v)`` (v starts at its
``beta_init`` 0.3), 72 uniform + 24 importance samples per ray. The RGB decoder sees the ray direction, the point's
features and the SDF decoder's geometry features; UniPAD's version also feeds the SDF gradient, which needs a second
derivative through ``grid_sample`` that torch does not have (see ``render.volume``): left out here. Points enter
the decoders in the grid box's normalised coordinates [-1, 1], the SDF is in those units.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from visionpad.render.volume import composite, importance_samples, neus_alpha, ray_box, uniform_samples

GEO_FEATURES = 15          # the SDF decoder's extra outputs, passed to the RGB decoder (UniPAD: SDF decoder out 16)
INV_S_RANGE = (1e-6, 1e6)  # NeuS's clip of the inverse deviation


class FeatureMLP(nn.Module):
    """x = W_p p; per block x = act(L_k(x + W_k f)); out = L_out(x + W_out f): the point's features enter every
    block."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int, blocks: int, act: nn.Module):
        super().__init__()
        self.fc_p = nn.Linear(3, hidden)
        self.fc_f = nn.ModuleList(nn.Linear(in_dim, hidden) for _ in range(blocks + 1))
        self.blocks = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(blocks))
        self.out = nn.Linear(hidden, out_dim)
        self.act = act

    def forward(self, p: torch.Tensor, f: torch.Tensor) -> torch.Tensor:  # [..., 3], [..., in_dim]
        x = self.fc_p(p)
        for lin, inj in zip(self.blocks, self.fc_f):
            x = self.act(lin(x + inj(f)))
        return self.out(x + self.fc_f[-1](f))


class VolumeField(nn.Module):
    def __init__(self, channels: int, grid_min, grid_max, field_channels: int = 32, sdf_hidden: int = 16,
                 sdf_blocks: int = 5, rgb_hidden: int = 16, rgb_blocks: int = 3, variance_init: float = 0.3):
        super().__init__()
        self.render_conv = nn.Conv3d(channels, field_channels, 1)
        self.sdf = FeatureMLP(field_channels, 1 + GEO_FEATURES, sdf_hidden, sdf_blocks, nn.Softplus(beta=100))
        self.rgb = FeatureMLP(field_channels + GEO_FEATURES + 3, 3, rgb_hidden, rgb_blocks, nn.ReLU())
        self.variance = nn.Parameter(torch.tensor(float(variance_init)))
        self.register_buffer("grid_min", torch.tensor(grid_min, dtype=torch.float32), persistent=False)
        self.register_buffer("grid_max", torch.tensor(grid_max, dtype=torch.float32), persistent=False)

    def forward(self, op: str, *args):
        """``op`` "features" or "render_rays" with that method's arguments: the entry through which
        ``torch.func.functional_call`` runs the field with other (the warp path's detached) parameters."""
        if op not in ("features", "render_rays"):
            raise ValueError(f"VolumeField op must be 'features' or 'render_rays', got {op!r}")
        return getattr(self, op)(*args)

    def inv_s(self) -> torch.Tensor:
        return torch.exp(10.0 * self.variance).clamp(*INV_S_RANGE)

    def features(self, volume: torch.Tensor) -> torch.Tensor:  # [B, C, X, Y, Z] -> [B, Cf, X, Y, Z]
        return self.render_conv(volume)

    def normalise(self, pts: torch.Tensor) -> torch.Tensor:  # [..., 3] metres -> [-1, 1] over the grid box
        return 2 * (pts - self.grid_min) / (self.grid_max - self.grid_min) - 1

    def sample(self, feat: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
        """Trilinear features [R, n, Cf] of one volume ``feat`` [1, Cf, X, Y, Z] at ``pts`` [R, n, 3] (voxel centres
        at align_corners=False positions, as ``geometry.voxels``); zero outside."""
        g = self.normalise(pts)[..., [2, 1, 0]]                       # grid_sample's (x, y, z) = our (Z, Y, X)
        R, n = pts.shape[:2]
        out = F.grid_sample(feat, g.reshape(1, R, n, 1, 3), mode="bilinear", align_corners=False)  # [1,Cf,R,n,1]
        return out[0, :, :, :, 0].permute(1, 2, 0)

    def query(self, feat, pts, dirs=None, f=None):
        """SDF [R, n] (and colour [R, n, 3] when ``dirs`` [R, 3] is given) at ``pts`` [R, n, 3]; ``f``: their
        features when already sampled."""
        f = self.sample(feat, pts) if f is None else f
        p = self.normalise(pts)
        h = self.sdf(p, f)
        if dirs is None:
            return h[..., 0], None
        d = F.normalize(dirs, dim=-1)[:, None].expand(-1, pts.shape[1], -1)
        return h[..., 0], torch.sigmoid(self.rgb(p, torch.cat([d, f, h[..., 1:]], -1)))

    def render_rays(self, feat: torch.Tensor,   # [1, Cf, X, Y, Z] one volume's field features
                    o: torch.Tensor,            # [R, 3] ray origins (reference ego frame)
                    d: torch.Tensor,            # [R, 3] directions, camera z = 1
                    near: float, far: float, samples: int, importance: int):
        """(color [R, 3], accumulated depth [R], opacity [R]) of each ray (see ``render.volume``)."""
        t_in, t_out, hit = ray_box(o, d, self.grid_min, self.grid_max, near, far)
        t = uniform_samples(t_in, t_out, samples)
        inv_s = self.inv_s()
        pts = o[:, None] + d[:, None] * t[..., None]
        f = self.sample(feat, pts)  # sampled once: the coarse pass reads them detached, the render with gradient
        if importance > 0:
            with torch.no_grad():
                sdf_c, _ = self.query(feat, pts, f=f.detach())
                _, _, _, w = composite(neus_alpha(sdf_c, inv_s), torch.zeros(*sdf_c.shape, 3, dtype=t.dtype,
                                                                              device=t.device)[:, 1:],
                                       0.5 * (t[:, 1:] + t[:, :-1]))
                t_new = importance_samples(t, w, importance)
            pts_new = o[:, None] + d[:, None] * t_new[..., None]
            t, order = torch.sort(torch.cat([t, t_new], 1), 1)
            pts = torch.cat([pts, pts_new], 1).gather(1, order[..., None].expand(-1, -1, 3))
            f = torch.cat([f, self.sample(feat, pts_new)], 1).gather(1, order[..., None].expand(-1, -1, f.shape[-1]))
        sdf, rgb = self.query(feat, pts, d, f=f)
        alpha = neus_alpha(sdf, inv_s) * hit[:, None].to(sdf.dtype)
        color, depth, acc, _ = composite(alpha, rgb[:, :-1], 0.5 * (t[:, 1:] + t[:, :-1]))
        return color, depth, acc
