"""decoder=volume, the UniPAD-style pre-training arm: its loss falls, resume is exact, its encoder loads into a
fine-tune as the Gaussian arm's does, eval renders whole images, the patch photometric term is the image one."""

from __future__ import annotations

import json

import pytest
import torch

from visionpad.config import ConfigError, make_config
from visionpad.losses.photometric import photometric_loss, photometric_patch_loss
from visionpad.model.encoder import ENCODER_PREFIXES
from visionpad.model.volume_pad import CENTRE, VolumePAD, patch_pixels, sample_centres
from visionpad.train import build
from visionpad.train.checkpoint import load_checkpoint
from visionpad.train.encoder_init import load_encoder
from visionpad.train.pretrain import run_pretrain
from visionpad.train.tasks import fresh_model

from ..train.test_finetune import check_exact_resume

TINY = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
        "vel_hidden=8", "warmup_steps=2", "log_every=1", "preview_every=3", "ckpt_every=100", "schedule_steps=12",
        "decoder=volume", "vr_rays=90", "vr_samples=24", "vr_importance=8", "lr=3e-3"]


def cfg_for(steps, extra=()):
    return make_config("cpu-tiny", TINY + [f"max_steps={steps}"] + list(extra))


def losses(run, key="total"):
    return [json.loads(line)[key] for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_volume_pretraining_lowers_its_loss_and_resumes_exactly(shards, tmp_path):
    run = tmp_path / "long"
    run_pretrain(cfg_for(30, ["schedule_steps=30", "lr=1e-2"]), str(shards), str(run))
    for key in ("total", "img"):  # each step renders other random patches: means over 8 steps
        L = losses(run, key)
        assert len(L) == 30 and sum(L[-8:]) < 0.85 * sum(L[:8]), (key, L)
    rec = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    assert all(k in rec for k in ("img", "vel", "pc")), rec
    assert list((run / "previews").glob("*.png"))
    check_exact_resume(lambda steps: cfg_for(steps), shards, tmp_path, run=run_pretrain)


def test_volume_checkpoint_encoder_loads_into_a_finetune(shards, tmp_path):
    run = tmp_path / "vol"
    run_pretrain(cfg_for(1), str(shards), str(run))
    ck = load_checkpoint(run / "checkpoints" / "last.pt")
    assert any(k.startswith("field.") for k in ck["model"]) and not any(k.startswith("decoder.") for k in ck["model"])
    ft = make_config("cpu-tiny", [t for t in TINY if not t.startswith(("decoder", "vr_"))] +
                     ["task=detection", "init=scratch", "det_hidden=16"])
    torch.manual_seed(5)
    model = fresh_model(ft)
    load_encoder(model, run / "checkpoints" / "last.pt", ft)
    n = 0
    for k, v in ck["model"].items():
        if k.startswith(ENCODER_PREFIXES):
            assert torch.equal(model.state_dict()[k], v), k
            n += 1
    assert n > 10


def test_eval_renders_every_pixel_with_the_gaussian_arms_keys(shards):
    from visionpad.train.build import dataset

    cfg = cfg_for(1)
    torch.manual_seed(0)
    model = build.pretrain_model(cfg)
    assert isinstance(model, VolumePAD)
    batch = next(iter(torch.utils.data.DataLoader(dataset(cfg, str(shards), "train"), batch_size=1,
                                                  collate_fn=__import__("visionpad.datasets.collate",
                                                                        fromlist=["collate"]).collate)))
    model.eval()
    with torch.no_grad():
        out = model(batch, with_adjacent=False)
    V = batch["images"].shape[1]
    assert out["color"].shape == (1, V, 3, 18, 32) and out["depth"].shape == (1, V, 1, 18, 32)
    assert out["alpha"].shape == out["expected_depth"].shape == (1, V, 1, 18, 32)
    # the eval render of a pixel equals the training path's render of the same pixel (same field, same rays)
    model.train()
    uv = patch_pixels(torch.tensor([[5, 7], [20, 9]]))
    with torch.no_grad():
        feat = model.field.features(out["volume"])
        c, z, a = model._render(model.field.render_rays, feat, out["T_ref_cam"][0, 2], out["K_render"][0, 2], uv)
    torch.testing.assert_close(c, out["color"][0, 2][:, uv[..., 1], uv[..., 0]].permute(1, 2, 0))
    torch.testing.assert_close(z, out["depth"][0, 2, 0][uv[..., 1], uv[..., 0]])


def test_patch_photometric_term_equals_the_image_term_at_interior_pixels():
    g = torch.Generator().manual_seed(0)
    N, S, H, W = 2, 2, 14, 20
    target = torch.rand(N, 3, H, W, generator=g, dtype=torch.float64)
    sources = torch.rand(N, S, 3, H, W, generator=g, dtype=torch.float64)
    depth = 4 + torch.rand(N, 1, H, W, generator=g, dtype=torch.float64)
    alpha = torch.rand(N, 1, H, W, generator=g, dtype=torch.float64)
    K = torch.tensor([[12.0, 0, 9.5], [0, 12.0, 6.5], [0, 0, 1]], dtype=torch.float64).expand(N, 3, 3)
    K_src = K[:, None].expand(N, S, 3, 3)
    T = torch.eye(4, dtype=torch.float64).repeat(N, S, 1, 1)
    T[:, 0, 0, 3], T[:, 1, 1, 3], T[:, 1, 2, 3] = 0.3, -0.2, 0.4
    valid = torch.tensor([[True, True], [True, False]])
    _, full = photometric_loss(target, sources, depth, alpha, K, K_src, T, valid, 0.85, 0.3)
    centres = torch.stack(torch.meshgrid(torch.arange(1, W - 1), torch.arange(1, H - 1), indexing="xy"), -1).reshape(-1, 2)
    uv = patch_pixels(centres).expand(N, -1, -1, -1)                                  # [N, P, 9, 2]
    pick = lambda x: x[torch.arange(N)[:, None, None], :, uv[..., 1], uv[..., 0]]   # noqa: E731  [N,P,9,C]
    _, patch = photometric_patch_loss(pick(target), uv, sources, pick(depth)[..., 0], pick(alpha)[..., CENTRE, 0], K,
                                      K_src, T, valid, 0.85, 0.3)
    want = full["error"][:, 0, centres[:, 1], centres[:, 0]]
    # the image loss's border clamp makes pixels that project outside differ: compare where both are defined
    torch.testing.assert_close(patch["error"][:, 0], want)
    assert (want > 0).float().mean() > 0.2


def test_patch_centres_prefer_lidar_pixels():
    torch.manual_seed(0)
    lidar = torch.zeros(18, 32)
    lidar[10, 5] = lidar[3, 20] = 7.0
    c = sample_centres(40, 32, 18, lidar, 0.5, "cpu")
    on = [(int(u), int(v)) in {(5, 10), (20, 3)} for u, v in c]
    assert sum(on) >= 20 and all(1 <= int(u) <= 30 and 1 <= int(v) <= 16 for u, v in c)


@pytest.mark.parametrize("key,value,match", [
    ("decoder", "nerf", "gaussian | volume"), ("vr_rays", "4", ">= 9"), ("vr_samples", "1", ">= 2"),
    ("vr_lidar_ratio", "1.5", r"\[0, 1\]"), ("vr_importance", "-1", ">= 0"), ("vr_sdf_blocks", "0", ">= 1")])
def test_volume_keys_are_validated(key, value, match):
    with pytest.raises(ConfigError, match=match):
        make_config("cpu-tiny", TINY + [f"{key}={value}"])


def test_whole_image_terms_are_refused_on_the_volume_arm():
    with pytest.raises(ConfigError, match="needs whole rendered images"):
        make_config("cpu-tiny", TINY + ["w_spatial=0.1"])
    make_config("cpu-tiny", TINY + ["w_smooth=0.1"])  # smoothness exists on patches


def test_patch_smoothness_is_kornias_on_each_patch():
    from kornia.losses import inverse_depth_smoothness_loss

    from visionpad.losses.pretrain import patch_smoothness

    g = torch.Generator().manual_seed(3)
    for _ in range(5):
        disp = torch.rand(1, 1, 3, 3, generator=g, dtype=torch.float64)
        img = torch.rand(1, 3, 3, 3, generator=g, dtype=torch.float64)
        want = inverse_depth_smoothness_loss(disp, img)
        got = patch_smoothness(disp.reshape(1, 9), img[0].permute(1, 2, 0).reshape(1, 9, 3))
        torch.testing.assert_close(got, want)
    flat = patch_smoothness(torch.ones(2, 4, 9), torch.rand(2, 4, 9, 3, generator=g))
    assert flat == 0
