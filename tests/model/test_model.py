"""The assembled model on real batches from the datasets pipeline (cpu-tiny, tiny sizes)."""

import pytest
import torch

from visionpad.config import make_config
from visionpad.datasets import AdjacentFrameDataset, AugmentConfig, StreamingLoader
from visionpad.losses.pretrain import pretrain_losses
from visionpad.model.backbone import ConvNeXt
from visionpad.train import build

TINY = ["input_size=(64,36)", "render_size=(48,27)", "grid_dims=(16,16,4)", "voxel_channels=16", "feat_channels=16",
        "vel_hidden=16", "gs_hidden=32"]


@pytest.fixture(scope="module")
def batch(shards):
    ds = AdjacentFrameDataset(str(shards), batch_size=2, verify="none", augment=AugmentConfig(mask_ratio=0.3))
    return next(iter(StreamingLoader(ds)))


def _model(extra=()):
    torch.manual_seed(0)
    cfg = make_config("cpu-tiny", TINY + list(extra))
    return cfg, build.pretrain_model(cfg).train()


def test_forward_backward_shapes_finite(batch):
    cfg, m = _model()
    out = m(batch)
    B, V = batch["images"].shape[:2]
    assert out["color"].shape == (B, V, 3, 27, 48) and out["depth"].shape == (B, V, 1, 27, 48)
    assert out["volume"].shape == (B, 16, 16, 16, 4) and out["velocity"].shape == (B, 2, 16, 16, 4)
    assert out["warped_color"].shape == (B, V, 3, 27, 48)
    L = pretrain_losses(build.loss_spec(cfg), batch, out)
    assert set(L) == {"total", "img", "vel", "pc"} and all(torch.isfinite(v) for v in L.values())
    L["total"].backward()
    for n, p in m.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all(), n


@pytest.mark.parametrize("per_camera", [False, True])
def test_velocity_loss_updates_only_the_velocity_head(batch, per_camera):
    cfg, m = _model([f"warp_per_camera={per_camera}"])
    L = pretrain_losses(build.loss_spec(cfg), batch, m(batch))
    L["vel"].backward(retain_graph=True)
    vel_grads = [p.grad for p in m.velocity_head.parameters()]
    assert any(g is not None and g.abs().sum() > 0 for g in vel_grads)
    for name, mod in (("backbone", m.backbone), ("neck", m.neck), ("view_transform", m.view_transform), ("decoder", m.decoder)):
        for n, p in mod.named_parameters():
            assert p.grad is None or (p.grad == 0).all(), f"{name}.{n} got gradient from L_vel"
    m.zero_grad(set_to_none=True)
    L["total"].backward()
    for name, mod in (("backbone", m.backbone), ("neck", m.neck), ("view_transform", m.view_transform),
                      ("decoder", m.decoder), ("velocity_head", m.velocity_head)):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in mod.parameters()), name


def test_velocity_sparsity_is_the_mean_speed_and_trains_only_the_velocity_head(batch):
    cfg, m = _model(["w_vel_sparsity=0.5"])
    with torch.no_grad():  # a non-zero head, so the L1 has a value and a gradient
        m.velocity_head.mlp[-1].bias.copy_(torch.tensor([0.3, -0.2]))
    out = m(batch)
    L = pretrain_losses(build.loss_spec(cfg), batch, out)
    v = out["velocity"].detach()
    brute = sum(abs(float(x)) for x in v.flatten()) / v.numel()
    assert float(L["vel_sparsity"].detach()) == pytest.approx(brute, rel=1e-5)
    rest = cfg.w_img * L["img"] + cfg.w_vel * L["vel"] + cfg.w_pc * L["pc"]
    assert float(L["total"].detach()) == pytest.approx(float((rest + 0.5 * L["vel_sparsity"]).detach()), rel=1e-6)
    L["vel_sparsity"].backward()
    assert m.velocity_head.mlp[-1].bias.grad.abs().sum() > 0
    for name, mod in (("backbone", m.backbone), ("view_transform", m.view_transform), ("decoder", m.decoder)):
        for n, p in mod.named_parameters():
            assert p.grad is None or (p.grad == 0).all(), f"{name}.{n} got gradient from the sparsity term"
    cfg0, m0 = _model()
    assert "vel_sparsity" not in pretrain_losses(build.loss_spec(cfg0), batch, m0(batch))  # off by default: the paper's objective


def test_velocity_loss_reaches_the_whole_model_when_not_isolated(batch):
    cfg, m = _model(["vel_isolated=false"])
    L = pretrain_losses(build.loss_spec(cfg), batch, m(batch))
    L["vel"].backward()
    for name, mod in (("backbone", m.backbone), ("view_transform", m.view_transform), ("decoder", m.decoder),
                      ("velocity_head", m.velocity_head)):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in mod.parameters()), name


def test_decoder_ranges_and_filtered_gaussians_never_reach_the_rasterizer(batch, monkeypatch):
    import visionpad.model.visionpad as mv

    seen = []
    real = mv.rasterize

    def spy(means, quats, scales, opacities, *a, **k):
        seen.append(opacities.detach().min())
        return real(means, quats, scales, opacities, *a, **k)

    monkeypatch.setattr(mv, "rasterize", spy)
    cfg, m = _model()
    with torch.no_grad():
        m.decoder.mlp[-1].bias[10] = -0.02  # a good part of the opacities <= 0
        out = m(batch)
    gs = out["gaussians"]
    off = gs["means"] - m.decoder.centres
    assert off.abs().max() <= cfg.offset_scale / 2 + 1e-6
    assert gs["scales"].min() >= cfg.scale_min and gs["scales"].max() <= cfg.scale_max
    torch.testing.assert_close(gs["quats"].norm(dim=-1), torch.ones(gs["quats"].shape[:2]))
    assert gs["opacities"].abs().max() <= 1 and (gs["opacities"] <= 0).float().mean() > 0.1
    assert seen and all(s > 0 for s in seen)


def test_ablation_switches(batch):
    for extra, keys in ((["use_velocity=false", "use_photometric=false", "opacity_filter=false"], {"img"}),
                        (["use_velocity=false"], {"img", "pc"}), (["use_photometric=false"], {"img", "vel"})):
        cfg, m = _model(extra)
        L = pretrain_losses(build.loss_spec(cfg), batch, m(batch))
        assert set(L) - {"total"} == keys


def test_timm_state_dict_loads():
    depths, dims = (1, 1, 2, 1), (8, 16, 24, 32)
    sd = {"stem.0.weight": torch.randn(8, 3, 4, 4), "stem.0.bias": torch.randn(8),
          "stem.1.weight": torch.randn(8), "stem.1.bias": torch.randn(8),
          "head.norm.weight": torch.randn(32), "head.norm.bias": torch.randn(32),
          "head.fc.weight": torch.randn(1000, 32), "head.fc.bias": torch.randn(1000)}
    for i, (d, c) in enumerate(zip(depths, dims)):
        if i > 0:
            sd[f"stages.{i}.downsample.0.weight"] = torch.randn(dims[i - 1])
            sd[f"stages.{i}.downsample.0.bias"] = torch.randn(dims[i - 1])
            sd[f"stages.{i}.downsample.1.weight"] = torch.randn(c, dims[i - 1], 2, 2)
            sd[f"stages.{i}.downsample.1.bias"] = torch.randn(c)
        for j in range(d):
            p = f"stages.{i}.blocks.{j}."
            sd.update({p + "gamma": torch.randn(c), p + "conv_dw.weight": torch.randn(c, 1, 7, 7),
                       p + "conv_dw.bias": torch.randn(c),
                       p + "norm.weight": torch.randn(c), p + "norm.bias": torch.randn(c),
                       p + "mlp.fc1.weight": torch.randn(4 * c, c), p + "mlp.fc1.bias": torch.randn(4 * c),
                       p + "mlp.fc2.weight": torch.randn(c, 4 * c), p + "mlp.fc2.bias": torch.randn(c)})
    net = ConvNeXt(depths, dims)
    net.load_timm_state_dict(sd)  # strict: every backbone key present, nothing extra
    assert torch.equal(net.stages[2].blocks[1].mlp.fc2.weight, sd["stages.2.blocks.1.mlp.fc2.weight"])
    outs = net(torch.randn(1, 3, 64, 64))
    assert [o.shape[1] for o in outs] == list(dims) and [o.shape[-1] for o in outs] == [16, 8, 4, 2]




def test_paper_and_light_presets_construct():
    for p, n_min in (("light", 25e6), ("paper", 45e6)):
        m = build.pretrain_model(make_config(p))
        assert sum(x.numel() for x in m.backbone.parameters()) > n_min


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_paper_forward_on_gpu():
    cfg = make_config("paper")
    m = build.pretrain_model(cfg).cuda().eval()
    B, V = 1, 6
    batch = {"images": torch.rand(B, V, 3, 900, 1600, device="cuda"), "K": torch.eye(3, device="cuda").expand(B, V, 3, 3).clone(),
             "T_ego_cam": torch.eye(4, device="cuda").expand(B, V, 4, 4).clone(),
             "T_global_ego": torch.eye(4, device="cuda", dtype=torch.float64).expand(B, V, 4, 4).clone()}
    batch["K"][..., 0, 0] = batch["K"][..., 1, 1] = 1260.0
    batch["K"][..., 0, 2], batch["K"][..., 1, 2] = 800.0, 450.0
    with torch.no_grad():
        out = m(batch, with_adjacent=False)
    assert out["color"].shape == (1, 6, 3, 360, 640)


def test_per_camera_and_single_warps_agree_when_the_cameras_share_a_frame(batch):
    """With every adjacent image at camera 0's ego pose and time, the V per-camera target frames are the one
    frame of the single warp: both paths render the same warped images."""
    import copy

    b = copy.deepcopy(batch)
    adj = b["adjacent"][1]
    adj["T_global_ego"][:] = adj["T_global_ego"][:, :1].clone()
    adj["timestamp_us"][:] = adj["timestamp_us"][:, :1].clone()
    outs = []
    for per_camera in (False, True):
        cfg, m = _model([f"warp_per_camera={per_camera}"])
        with torch.no_grad():
            m.velocity_head.mlp[-1].bias.copy_(torch.tensor([1.5, -0.7]))  # a real warp, not the identity
            outs.append(m(b)["warped_color"])
    assert outs[0].shape == outs[1].shape and outs[0].abs().sum() > 0
    torch.testing.assert_close(outs[0], outs[1], atol=1e-4, rtol=1e-4)
