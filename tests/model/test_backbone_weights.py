"""backbone_init: ConvNeXt checkpoints in timm, facebook-official, mmpretrain and SparK naming load to the same
tensors; a mismatched one is refused. The facebook model is written here from the ConvNeXt paper's layout (its own
module names), independently of the name mapping, and both networks must compute the same features."""

from __future__ import annotations

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from visionpad.model.backbone import ConvNeXt
from visionpad.model.backbone_weights import BackboneInitError, load_backbone

DEPTHS, DIMS = (1, 1, 2, 1), (16, 32, 64, 128)


class _LN(nn.Module):  # facebook's LayerNorm(data_format="channels_first"): over C of [N, C, H, W]
    def __init__(self, c):
        super().__init__()
        self.weight, self.bias = nn.Parameter(torch.randn(c)), nn.Parameter(torch.randn(c))

    def forward(self, x):
        u = x.mean(1, keepdim=True)
        s = (x - u).pow(2).mean(1, keepdim=True)
        return self.weight[:, None, None] * (x - u) / torch.sqrt(s + 1e-6) + self.bias[:, None, None]


class _Block(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.dwconv = nn.Conv2d(d, d, 7, padding=3, groups=d)
        self.norm = nn.LayerNorm(d, eps=1e-6)
        self.pwconv1, self.pwconv2 = nn.Linear(d, 4 * d), nn.Linear(4 * d, d)
        self.gamma = nn.Parameter(torch.randn(d))

    def forward(self, x):
        y = self.dwconv(x).permute(0, 2, 3, 1)
        y = self.pwconv2(F.gelu(self.pwconv1(self.norm(y)))) * self.gamma
        return x + y.permute(0, 3, 1, 2)


class FacebookConvNeXt(nn.Module):
    def __init__(self):
        super().__init__()
        self.downsample_layers = nn.ModuleList([nn.Sequential(nn.Conv2d(3, DIMS[0], 4, 4), _LN(DIMS[0]))] + [
            nn.Sequential(_LN(DIMS[i - 1]), nn.Conv2d(DIMS[i - 1], DIMS[i], 2, 2)) for i in range(1, 4)])
        self.stages = nn.ModuleList([nn.Sequential(*[_Block(DIMS[i]) for _ in range(DEPTHS[i])]) for i in range(4)])
        self.norm, self.head = nn.LayerNorm(DIMS[-1]), nn.Linear(DIMS[-1], 1000)

    def forward(self, x):
        outs = []
        for down, stage in zip(self.downsample_layers, self.stages):
            x = stage(down(x))
            outs.append(x)
        return outs


def _mmpretrain(fb_state: dict) -> dict:
    ren = {"dwconv": "depthwise_conv", "pwconv1": "pointwise_conv1", "pwconv2": "pointwise_conv2"}
    out = {}
    for k, v in fb_state.items():
        parts = k.split(".")
        if parts[0] == "stages":
            parts[3] = ren.get(parts[3], parts[3])
        if parts[0] == "norm":
            parts[0] = "norm3"
        out["backbone." + ".".join(parts)] = v
    return {"meta": {"mmpretrain_version": "1.2.0"}, "state_dict": out}


@pytest.fixture(scope="module")
def facebook():
    torch.manual_seed(0)
    return FacebookConvNeXt().eval()


def _ours():
    return ConvNeXt(DEPTHS, DIMS).eval()


def test_facebook_names_load_to_the_same_network(facebook, tmp_path):
    torch.save({"model": facebook.state_dict()}, tmp_path / "fb.pth")
    bb = _ours()
    rep = load_backbone(bb, tmp_path / "fb.pth")
    assert rep.naming == "facebook" and rep.loaded_fraction == 1.0 and not rep.missing and not rep.unexpected
    assert sorted(rep.ignored) == ["head.bias", "head.weight", "norm.bias", "norm.weight"]
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        for a, b in zip(bb(x), facebook(x)):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("style", ["timm", "mmpretrain", "spark"])
def test_other_namings_load_the_same_tensors(facebook, tmp_path, style):
    ref = _ours()
    load_backbone(ref, _save(tmp_path / "fb.pth", {"model": facebook.state_dict()}))
    if style == "timm":
        obj = {**ref.state_dict(), "head.fc.weight": torch.zeros(1000, DIMS[-1]), "head.norm.weight": torch.ones(4)}
    elif style == "mmpretrain":
        obj = _mmpretrain(facebook.state_dict())
    else:  # SparK's pre-training checkpoint: facebook names under its sparse encoder, in a DDP wrapper
        obj = {"module": {f"module.sparse_encoder.sp_cnn.{k}": v for k, v in facebook.state_dict().items()}}
    bb = _ours()
    rep = load_backbone(bb, _save(tmp_path / f"{style}.pth", obj))
    assert rep.loaded_fraction == 1.0 and not rep.missing and not rep.unexpected
    for k, v in ref.state_dict().items():
        assert torch.equal(bb.state_dict()[k], v), k


def test_mmpretrain_conv_pointwise_layers(facebook, tmp_path):
    """mmpretrain with linear_pw_conv=False stores the pointwise layers as 1x1 convolutions."""
    obj = _mmpretrain(facebook.state_dict())
    sd = obj["state_dict"]
    for k in list(sd):
        if "pointwise_conv" in k and k.endswith("weight"):
            sd[k] = sd[k][:, :, None, None]
    bb = _ours()
    load_backbone(bb, _save(tmp_path / "mm.pth", obj))
    assert torch.equal(bb.state_dict()["stages.2.blocks.1.mlp.fc1.weight"],
                       facebook.state_dict()["stages.2.1.pwconv1.weight"])


def test_mismatched_checkpoint_is_refused(tmp_path):
    wide = ConvNeXt(DEPTHS, (32, 64, 128, 256)).state_dict()
    bb = _ours()
    before = {k: v.clone() for k, v in bb.state_dict().items()}
    with pytest.raises(BackboneInitError, match=r"only 0\.0 % .*of another shape.*backbone_dims"):
        load_backbone(bb, _save(tmp_path / "wide.pth", wide))
    assert all(torch.equal(bb.state_dict()[k], v) for k, v in before.items())  # nothing half-loaded
    # most names right, but a stage missing: still refused (a silent non-strict load would train it random)
    part = {k: v for k, v in _ours().state_dict().items() if not k.startswith("stages.3.")}
    with pytest.raises(BackboneInitError, match="missing"):
        load_backbone(_ours(), _save(tmp_path / "part.pth", part))
    with pytest.raises(BackboneInitError, match="none of the ConvNeXt namings"):
        load_backbone(_ours(), _save(tmp_path / "resnet.pth", {"conv1.weight": torch.zeros(8, 3, 7, 7)}))
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(BackboneInitError, match="not a torch checkpoint"):
        load_backbone(_ours(), tmp_path / "junk.pth")


def test_code_in_the_pickle_is_never_run(tmp_path):
    class Evil:
        def __reduce__(self):
            return (exec, ("raise SystemExit('ran')",))

    torch.save({"model": {"stem.0.weight": torch.zeros(1)}, "x": Evil()}, tmp_path / "evil.pth")
    with pytest.raises(BackboneInitError, match="not a torch checkpoint"):
        load_backbone(_ours(), tmp_path / "evil.pth")


def _save(path, obj):
    torch.save(obj, path)
    return path
