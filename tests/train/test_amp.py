"""bf16 autocast: the networks run in bf16, geometry (rasterizer, warp, view-transform projection,
photometric reprojection) stays float32 and gives the same result as outside autocast. Exercised
on CPU autocast, the same code path as CUDA (no GPU in CI)."""

import json

import torch

from visionpad.config import make_config
from visionpad.geometry.voxels import warp_volume
from visionpad.model.view_transform import sample_image_features
from visionpad.render import rasterize
from visionpad.train.pretrain import run_pretrain
from visionpad.train import build

BF16 = dict(device_type="cpu", dtype=torch.bfloat16)


def _gaussians(n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 2 + torch.tensor([0.0, 0.0, 8.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.4 + 0.1
    opac = torch.rand(n, generator=g) * 0.9 + 0.05
    cols = torch.rand(n, 3, generator=g)
    view = torch.eye(4)[None]
    K = torch.tensor([[[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]])
    return means, quats, scales, opac, cols, view, K


def test_rasterizer_under_autocast_is_float32_and_unchanged():
    args = _gaussians()
    ref = rasterize(*args, 32, 24)
    with torch.autocast(**BF16):
        got = rasterize(*args, 32, 24)
        got_bf16_inputs = rasterize(*(a.bfloat16() for a in args), 32, 24)
    assert got.color.dtype == torch.float32 and got.depth.dtype == torch.float32
    assert torch.equal(got.color, ref.color) and torch.equal(got.depth, ref.depth)
    # bf16 inputs are promoted, so the only difference is the rounding of the inputs themselves
    ref_rounded = rasterize(*(a.bfloat16().float() for a in args), 32, 24)
    assert torch.equal(got_bf16_inputs.color, ref_rounded.color)


def test_warp_and_view_transform_under_autocast_match_float32():
    g = torch.Generator().manual_seed(1)
    vol = torch.rand(1, 4, 8, 8, 2, generator=g)
    vel = torch.randn(1, 2, 8, 8, 2, generator=g)
    T = torch.eye(4)[None]
    T[0, 0, 3] = 0.7
    dt = torch.tensor([0.1])
    lo, hi = (-8.0, -8.0, -1.0), (8.0, 8.0, 3.0)
    ref = warp_volume(vol, vel, T, dt, lo, hi)
    with torch.autocast(**BF16):
        got = warp_volume(vol, vel, T, dt, lo, hi)
        got_bf16_inputs = warp_volume(vol.bfloat16(), vel.bfloat16(), T, dt, lo, hi)  # as a network under autocast gives them
    assert got.dtype == torch.float32 and torch.equal(got, ref)
    assert torch.equal(got_bf16_inputs, warp_volume(vol.bfloat16().float(), vel.bfloat16().float(), T, dt, lo, hi))

    feats = torch.rand(1, 2, 3, 6, 10, generator=g)
    centres = torch.stack(torch.meshgrid(torch.linspace(2, 20, 5), torch.linspace(-5, 5, 4), torch.tensor([0.0, 1.0]),
                                         indexing="ij"), -1)
    T_ref_cam = torch.eye(4).repeat(1, 2, 1, 1)
    T_ref_cam[..., :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera looks along +x
    K = torch.tensor([[40.0, 0, 40], [0, 40.0, 24], [0, 0, 1]]).repeat(1, 2, 1, 1)
    ref_v, ref_c = sample_image_features(feats, 8, centres, T_ref_cam, K)
    with torch.autocast(**BF16):
        got_v, got_c = sample_image_features(feats, 8, centres, T_ref_cam, K)
        low_v, _ = sample_image_features(feats.bfloat16(), 8, centres, T_ref_cam, K)
    assert torch.equal(got_v, ref_v) and torch.equal(got_c, ref_c) and ref_c.sum() > 0
    assert low_v.dtype == torch.float32
    assert torch.equal(low_v, sample_image_features(feats.bfloat16().float(), 8, centres, T_ref_cam, K)[0])


def test_model_networks_run_in_bf16_under_autocast(shards):
    from visionpad.datasets import AdjacentFrameDataset, StreamingLoader

    cfg = make_config("cpu-tiny", ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)",
                                   "voxel_channels=8", "feat_channels=8", "vel_hidden=8", "gs_hidden=16"])
    torch.manual_seed(0)
    model = build.pretrain_model(cfg)
    seen = {}

    def hook(module, inputs, output):
        seen["stem conv"] = output.dtype

    model.backbone.stem[0].register_forward_hook(hook)
    batch = next(iter(StreamingLoader(AdjacentFrameDataset(str(shards), shuffle=False, offsets=(-1, 1)))))
    with torch.autocast(**BF16):
        out = model(batch)
    assert seen["stem conv"] == torch.bfloat16
    assert out["color"].dtype == torch.float32 and out["warped_color"].dtype == torch.float32
    assert torch.isfinite(out["color"]).all() and torch.isfinite(out["expected_depth"]).all()


def test_pretrain_with_bf16_autocast_steps_and_stays_finite(shards, tmp_path):
    cfg = make_config("cpu-tiny", ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)",
                                   "voxel_channels=8", "feat_channels=8", "vel_hidden=8", "gs_hidden=16",
                                   "max_steps=3", "schedule_steps=3", "warmup_steps=1", "log_every=1",
                                   "preview_every=0", "amp_on_cpu=True"])
    res = run_pretrain(cfg, str(shards), str(tmp_path / "run"))
    recs = [json.loads(l) for l in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert res["steps"] == 3 and all(not r["skipped"] for r in recs)
    assert all(torch.isfinite(torch.tensor([r["total"], r["grad_norm"]])).all() for r in recs)
