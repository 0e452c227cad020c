"""ConvNeXt written in torch with timm's parameter names, plus a light neck to one feature stride.

A timm checkpoint (``timm.create_model('convnext_small').state_dict()``) loads with
:meth:`ConvNeXt.load_timm_state_dict`: the names are identical (stem.0/1, stages.i.downsample.0/1,
stages.i.blocks.j.{conv_dw,norm,mlp.fc1,mlp.fc2,gamma}); only the classifier (``head.*``) and
``norm_pre`` are not used and are dropped.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

LAYER_NORM_EPS = 1e-6  # timm ConvNeXt's


class LayerNorm2d(nn.LayerNorm):
    """LayerNorm over channels of [B, C, H, W]."""

    def forward(self, x):
        return F.layer_norm(x.permute(0, 2, 3, 1), self.normalized_shape, self.weight, self.bias, self.eps).permute(0, 3, 1, 2)


class Mlp(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class ConvNeXtBlock(nn.Module):
    def __init__(self, dim, drop_path=0.0, ls_init=1e-6):
        super().__init__()
        self.conv_dw = nn.Conv2d(dim, dim, 7, padding=3, groups=dim)
        self.norm = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.mlp = Mlp(dim, 4 * dim)
        self.gamma = nn.Parameter(ls_init * torch.ones(dim))
        self.drop_path = drop_path

    def forward(self, x):
        y = self.conv_dw(x).permute(0, 2, 3, 1)
        y = (self.mlp(self.norm(y)) * self.gamma).permute(0, 3, 1, 2)
        if self.training and self.drop_path > 0:
            keep = torch.rand(x.shape[0], 1, 1, 1, device=x.device) >= self.drop_path
            y = y * keep / (1 - self.drop_path)
        return x + y


class ConvNeXtStage(nn.Module):
    def __init__(self, cin, cout, depth, drop_paths, first):
        super().__init__()
        self.downsample = nn.Identity() if first else nn.Sequential(LayerNorm2d(cin, eps=LAYER_NORM_EPS),
                                                                    nn.Conv2d(cin, cout, 2, stride=2))
        self.blocks = nn.Sequential(*[ConvNeXtBlock(cout, dp) for dp in drop_paths])

    def forward(self, x):
        return self.blocks(self.downsample(x))


class ConvNeXt(nn.Module):
    """Strides 4, 8, 16, 32 for the four stages. ``depths``/``dims``: tiny (3,3,9,3)/(96,..,768),
    small (3,3,27,3)/(96,..,768), or anything custom."""

    def __init__(self, depths=(3, 3, 9, 3), dims=(96, 192, 384, 768), drop_path=0.0):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, dims[0], 4, stride=4), LayerNorm2d(dims[0], eps=LAYER_NORM_EPS))
        total = sum(depths)
        dps = [drop_path * i / max(total - 1, 1) for i in range(total)]
        stages, k = [], 0
        for i, d in enumerate(depths):
            stages.append(ConvNeXtStage(dims[max(i - 1, 0)], dims[i], d, dps[k:k + d], first=i == 0))
            k += d
        self.stages = nn.Sequential(*stages)
        self.dims = tuple(dims)

    def forward(self, x):  # [N, 3, H, W] -> list of 4 feature maps
        x = self.stem(x)
        outs = []
        for s in self.stages:
            x = s(x)
            outs.append(x)
        return outs

    def load_timm_state_dict(self, state: dict, strict: bool = True):
        state = {k: v for k, v in state.items() if not k.startswith(("head.", "norm_pre."))}
        return self.load_state_dict(state, strict=strict)


class Neck(nn.Module):
    """Project stages 2-4 to ``channels``, upsample to ``stride`` and sum (FPN-lite)."""

    def __init__(self, dims, channels, stride):
        super().__init__()
        self.stride = stride
        self.lateral = nn.ModuleList([nn.Conv2d(d, channels, 1) for d in dims[1:]])
        self.out = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), nn.BatchNorm2d(channels), nn.ReLU(inplace=True))

    def forward(self, feats, image_hw):
        H, W = -(-image_hw[0] // self.stride), -(-image_hw[1] // self.stride)
        acc = 0
        for f, lat in zip(feats[1:], self.lateral):
            acc = acc + F.interpolate(lat(f), size=(H, W), mode="bilinear", align_corners=False)
        return self.out(acc)
