"""The paper's Table 5 Gaussian variants as config keys, checked on the decoder's output against the formulas."""

import pytest
import torch

from visionpad.config import ConfigError, make_config
from visionpad.geometry.voxels import voxel_centres
from visionpad.model.gaussian_decoder import GaussianDecoder
from visionpad.train import build

GRID = dict(grid_min=(-4.0, -4.0, -1.0), grid_max=(4.0, 4.0, 3.0), grid_dims=(4, 4, 2))
C, HIDDEN = 8, 16


def _decoder(**kw):
    torch.manual_seed(0)
    return GaussianDecoder(C, HIDDEN, GRID["grid_min"], GRID["grid_max"], GRID["grid_dims"], **kw)


def _volume():
    return torch.randn(2, C, *GRID["grid_dims"], generator=torch.Generator().manual_seed(1)) * 3


def _raw(dec, volume, per_anchor=1):  # the MLP's outputs, re-derived: [B, voxels, K, P]
    B = volume.shape[0]
    return dec.mlp(volume.reshape(B, C, -1).transpose(1, 2)).reshape(B, -1, per_anchor, dec.n_params)


def test_the_default_is_one_gaussian_per_voxel_with_the_paper_activations():
    dec, v = _decoder(), _volume()
    gs = dec(v)
    raw = _raw(dec, v)[:, :, 0]
    centres = voxel_centres(GRID["grid_min"], GRID["grid_max"], GRID["grid_dims"]).reshape(-1, 3)
    assert gs["means"].shape == (2, 4 * 4 * 2, 3)
    torch.testing.assert_close(gs["means"], centres + (torch.sigmoid(raw[..., :3]) - 0.5) * 0.25)
    torch.testing.assert_close(gs["scales"], 0.1 + 0.4 * torch.sigmoid(raw[..., 3:6]))
    torch.testing.assert_close(gs["quats"], raw[..., 6:10] / raw[..., 6:10].norm(dim=-1, keepdim=True))
    # the parameter shapes of every checkpoint written before the variants
    assert dict((k, tuple(t.shape)) for k, t in dec.state_dict().items()) == {
        "mlp.0.weight": (HIDDEN, C), "mlp.0.bias": (HIDDEN,), "mlp.2.weight": (14, HIDDEN), "mlp.2.bias": (14,)}


@pytest.mark.parametrize("k", [2, 3, 4])
def test_k_per_anchor_gives_k_times_the_voxels_each_within_its_anchors_offset_range(k):
    dec, v = _decoder(per_anchor=k), _volume()
    gs = dec(v)
    n_vox = 4 * 4 * 2
    assert gs["means"].shape == (2, k * n_vox, 3) and gs["colors"].shape == (2, k * n_vox, 3)
    assert gs["opacities"].shape == (2, k * n_vox)
    centres = voxel_centres(GRID["grid_min"], GRID["grid_max"], GRID["grid_dims"]).reshape(-1, 3)
    for i in range(k * n_vox):  # Gaussian i belongs to voxel i // k
        off = gs["means"][:, i] - centres[i // k]
        assert off.abs().max() <= 0.25 / 2 + 1e-6
    raw = _raw(dec, v, k)
    torch.testing.assert_close(gs["means"].reshape(2, n_vox, k, 3),
                               centres[:, None] + (torch.sigmoid(raw[..., :3]) - 0.5) * 0.25)
    # the k Gaussians of one anchor are distinct, and every one starts visible (the opacity bias of each)
    assert (gs["means"].reshape(2, n_vox, k, 3)[:, :, 0] - gs["means"].reshape(2, n_vox, k, 3)[:, :, 1]).abs().max() > 1e-3
    assert torch.all(dec.mlp[-1].bias.view(k, -1)[:, 10] == 0.2)


def test_fixed_rotation_is_the_identity_and_its_outputs_get_no_gradient():
    dec, v = _decoder(fixed_rotation=True), _volume()
    gs = dec(v)
    assert torch.equal(gs["quats"], torch.tensor([1.0, 0, 0, 0]).expand_as(gs["quats"]))
    (gs["means"].sum() + gs["scales"].sum() + gs["opacities"].sum() + gs["colors"].sum()).backward()
    g = dec.mlp[-1].weight.grad
    assert torch.all(g[6:10] == 0) and g[0:6].abs().sum() > 0


def test_fixed_scale_is_that_scale_on_every_axis_and_its_outputs_get_no_gradient():
    dec, v = _decoder(fixed_scale=0.4), _volume()
    gs = dec(v)
    assert torch.all(gs["scales"] == 0.4)
    (gs["means"].sum() + gs["quats"].sum() + gs["opacities"].sum()).backward()
    g = dec.mlp[-1].weight.grad
    assert torch.all(g[3:6] == 0) and g[0:3].abs().sum() > 0


def test_absolute_means_span_the_grid_without_the_anchor():
    dec, v = _decoder(mean="absolute"), _volume()
    gs = dec(v)
    raw = _raw(dec, v)[:, :, 0]
    lo, hi = torch.tensor(GRID["grid_min"]), torch.tensor(GRID["grid_max"])
    torch.testing.assert_close(gs["means"], lo + torch.sigmoid(raw[..., :3]) * (hi - lo))
    assert torch.all(gs["means"] >= lo) and torch.all(gs["means"] <= hi)
    # the same raw outputs at another anchor give the same mean: nothing of the anchor's position is in it
    v2 = v.clone()
    v2[:, :, 0, 0, 0] = v[:, :, 3, 3, 1]
    torch.testing.assert_close(dec(v2)["means"][:, 0], gs["means"][:, -1])


@pytest.mark.parametrize("override, key", [
    ("gs_per_anchor=0", "gs_per_anchor"), ("gs_per_anchor=5", "gs_per_anchor"), ("gs_per_anchor=1.5", "gs_per_anchor"),
    ("gs_mean=relative", "gs_mean"), ("gs_scale=frozen", "gs_scale"), ("gs_rotation=none", "gs_rotation"),
    ("gs_fixed_scale=0", "gs_fixed_scale")])
def test_every_variant_key_is_validated_with_one_line(override, key):
    with pytest.raises(ConfigError) as e:
        make_config("cpu-tiny", [override])
    msg = str(e.value)
    assert key in msg and "\n" not in msg


def test_the_variants_build_a_model_that_trains(batch_for_variants):
    from visionpad.losses.pretrain import pretrain_losses

    torch.manual_seed(0)
    cfg = make_config("cpu-tiny", ["input_size=(64,36)", "render_size=(48,27)", "grid_dims=(16,16,4)",
                                   "voxel_channels=16", "feat_channels=16", "vel_hidden=16", "gs_hidden=32",
                                   "gs_per_anchor=2", "gs_scale=fixed", "gs_fixed_scale=0.4", "gs_rotation=fixed",
                                   "gs_mean=absolute"])
    m = build.pretrain_model(cfg).train()
    out = m(batch_for_variants)
    assert out["gaussians"]["means"].shape[1] == 2 * 16 * 16 * 4
    L = pretrain_losses(build.loss_spec(cfg), batch_for_variants, out)
    assert torch.isfinite(L["total"])
    L["total"].backward()
    assert m.decoder.mlp[-1].weight.grad.abs().sum() > 0


@pytest.fixture(scope="module")
def batch_for_variants(shards):
    from visionpad.datasets import AdjacentFrameDataset, StreamingLoader

    return next(iter(StreamingLoader(AdjacentFrameDataset(str(shards), batch_size=1, verify="none"))))
