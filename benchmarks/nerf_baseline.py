"""The baseline VisionPAD replaces: NeRF-style volume rendering of a voxel volume (as UniPAD does).

Per pixel ray: 96 uniform samples between near and far, trilinear feature sampling from the
volume (grid_sample), a small MLP to density and colour, and alpha compositing.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from visionpad.render.volume import composite, uniform_samples

SAMPLES_PER_RAY = 96


class TinyField(nn.Module):
    def __init__(self, C: int, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(C, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 4))

    def forward(self, f):
        out = self.net(f)
        return F.softplus(out[..., 0]), torch.sigmoid(out[..., 1:])


def volume_render(volume, field, viewmats, Ks, width, height, lo, hi, near=0.5, far=60.0):
    """volume [1,C,X,Y,Z]; returns rgb [V,H,W,3], depth [V,H,W]. Compositing is ``visionpad.render.volume``'s
    (the decoder=volume arm's), with NeRF's density opacity 1 - exp(-sigma delta) per interval."""
    V = viewmats.shape[0]
    jj, ii = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    pix = torch.stack([ii, jj, torch.ones_like(ii)], -1).reshape(-1, 3)          # [P,3]
    d_cam = pix @ torch.linalg.inv(Ks).transpose(-1, -2)                         # [V,P,3]
    cam2world = torch.linalg.inv(viewmats)
    d = d_cam @ cam2world[:, :3, :3].transpose(-1, -2)                           # [V,P,3] (camera z = 1)
    o = cam2world[:, None, :3, 3]
    R = V * d.shape[1]
    t = uniform_samples(torch.full((R,), near), torch.full((R,), far), SAMPLES_PER_RAY + 1)   # [R, S+1] sections
    t_mid = 0.5 * (t[:, 1:] + t[:, :-1])                                         # [R, S] sample points
    pts = o.expand(-1, d.shape[1], -1).reshape(R, 1, 3) + d.reshape(R, 1, 3) * t_mid[..., None]
    lo_t, hi_t = torch.tensor(lo), torch.tensor(hi)
    norm = 2 * (pts - lo_t) / (hi_t - lo_t) - 1
    grid = norm[..., [2, 1, 0]].reshape(1, R, SAMPLES_PER_RAY, 1, 3)
    feats = F.grid_sample(volume, grid, mode="bilinear", align_corners=False)    # [1,C,R,S,1]
    feats = feats[0, :, :, :, 0].permute(1, 2, 0)                                 # [R,S,C]
    sigma, rgb = field(feats)
    alpha = 1 - torch.exp(-sigma * (t[:, 1:] - t[:, :-1]))
    out_rgb, out_d, _, _ = composite(alpha, rgb, t_mid)
    return out_rgb.reshape(V, height, width, 3), out_d.reshape(V, height, width)
