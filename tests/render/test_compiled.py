"""The compiled CPU rasterizer: chosen by 'auto' where it builds, a clean fallback where it cannot; its projection
and binning equal the PyTorch stages (forward, backward, finite differences); the same model renders and gradients
as the PyTorch path (the per-case comparisons of the whole rasterizer run in test_rasterize.py)."""

import logging

import pytest
import torch

from visionpad.render import backends, compiled, rasterize
from visionpad.train import build
from tests.render.helpers import random_scene


def test_auto_falls_back_with_one_notice_and_cpp_is_refused_when_it_cannot_build(monkeypatch, caplog):
    monkeypatch.setattr(compiled, "SOURCES", (compiled.SOURCES[0].with_name("missing.cpp"),))
    monkeypatch.setattr(compiled, "_STATE", {})
    monkeypatch.delenv("VISIONPAD_RASTER_BACKEND", raising=False)
    scene = random_scene(0, N=10)
    with caplog.at_level(logging.WARNING, "visionpad.render.compiled"):
        a = rasterize(*scene, tile_size=4)                       # auto: the PyTorch path
        rasterize(*scene, tile_size=4)
    notices = [r for r in caplog.records if "unavailable" in r.getMessage()]
    assert len(notices) == 1 and "using the PyTorch one" in notices[0].getMessage()
    b = rasterize(*scene, tile_size=4, backend="torch")
    assert torch.equal(a.color, b.color)
    with pytest.raises(backends.BackendUnavailable, match="backend 'cpp' is unavailable"):
        rasterize(*scene, backend="cpp")
    with pytest.raises(ValueError, match="backend must be one of"):
        rasterize(*scene, backend="gpu")


needs_extension = pytest.mark.skipif("compiled.extension() is None", reason="the compiled CPU path cannot be built here")


def _stage_scene():
    """Two scenes of different cameras; Gaussians far outside the field of view (the EWA clamp), one behind a
    camera, one with a zero quaternion, one below the opacity cut."""
    means, quats, scales, opac, colors, viewmats, Ks, W, H = random_scene(21, N=30, V=3, W=20, H=14, batch=(2,))
    viewmats[1] = random_scene(22, N=1, V=3, W=20, H=14)[5]
    means[:, :4] = torch.tensor([[9.0, 0.0, 0.5], [0.0, 9.0, -0.5], [-9.0, 1.0, 0.0], [0.0, -9.0, 3.0]],
                                dtype=means.dtype)
    quats[0, 5] = 0.0
    opac[1, 6] = 1e-3
    return means, quats, scales, opac, colors, viewmats, Ks, W, H


@needs_extension
def test_compiled_projection_equals_pytorch_forward_and_backward():
    from visionpad.render._torch_impl import TORCH_STAGES

    means, quats, scales, opac, colors, viewmats, Ks, W, H = _stage_scene()
    g = torch.Generator().manual_seed(3)
    res = {}
    for use in (False, True):
        params = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, colors)]
        pr = (compiled.STAGES if use else TORCH_STAGES).project(*params, viewmats, Ks, W, H, 0.2, 50.0)
        g.manual_seed(3)
        w = [torch.randn(t.shape, generator=g, dtype=t.dtype) for t in (pr.m2d, pr.conic, pr.feat, pr.opac)]
        loss = sum((t * wt).sum() for t, wt in zip((pr.m2d, pr.conic, pr.feat, pr.opac), w))
        res[use] = (pr, torch.autograd.grad(loss, params))
    (pt, gt), (pc, gc) = res[False], res[True]
    assert torch.equal(pt.b, pc.b) and torch.equal(pt.v, pc.v) and pt.gaussians_kept == pc.gaussians_kept
    assert pt.b.numel() < 2 * 29 * 3                   # some pairs were culled (behind, faint)
    for name in ("m2d", "cov2d", "conic", "opac", "feat"):
        torch.testing.assert_close(getattr(pc, name), getattr(pt, name), atol=1e-12, rtol=1e-12, msg=name)
    for a, b, name in zip(gc, gt, ("means", "quats", "scales", "opacities", "colors")):
        assert b.abs().max() > 0, name
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9, msg=name)
    # the clamp of the EWA Jacobian was exercised: some pair's x/z or y/z lies beyond the field of view + margin
    x = (pt.m2d - Ks[pt.b, pt.v, :2, 2]) / torch.stack([Ks[pt.b, pt.v, 0, 0], Ks[pt.b, pt.v, 1, 1]], -1)
    assert (x.abs() > 1.3 * 0.5 * torch.tensor([W, H]) / Ks[pt.b, pt.v].diagonal(dim1=-2, dim2=-1)[:, :2]).any()


@needs_extension
def test_compiled_projection_gradcheck():
    means, quats, scales, _, _, viewmats, Ks, W, H = _stage_scene()
    b = torch.tensor([0] * 12 + [1] * 12)
    sel = torch.cat([torch.arange(12), torch.arange(12)])
    inputs = tuple(t[b, sel].clone().requires_grad_(True) for t in (means, quats, scales))

    def f(m, q, s):
        _, _, m2d, _, conic, z = compiled.project_pairs(m, q, s, b, viewmats, Ks, W, H, 0.2, 50.0)
        return m2d, conic, z

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


@needs_extension
@pytest.mark.parametrize("tile", [3, 4, 8])
def test_compiled_binning_equals_pytorch(tile):
    from visionpad.render._torch_impl import bin_to_tiles, project

    for scene in (_stage_scene(), random_scene(13, N=16, V=2, W=12, H=10, ties=True)):
        means, quats, scales, opac, colors, viewmats, Ks, W, H = scene
        if means.dim() == 2:
            means, quats, scales, opac, colors, viewmats, Ks = (t[None] for t in (means, quats, scales, opac, colors,
                                                                                viewmats, Ks))
        pr = project(means, quats, scales, opac, colors, viewmats, Ks, W, H, 0.2, 50.0)
        V = viewmats.shape[1]
        a, c = bin_to_tiles(pr, W, H, tile, V), compiled.bin_to_tiles(pr, W, H, tile, V)
        assert a.pairs.numel() > 0
        for name in ("pairs", "active", "counts", "starts"):
            assert torch.equal(getattr(a, name), getattr(c, name)), name
        assert (a.tiles_x, a.tiles_y, a.visible_pairs) == (c.tiles_x, c.tiles_y, c.visible_pairs)


@needs_extension
def test_the_model_renders_and_learns_the_same_with_either_cpu_backend(shards):
    from visionpad.config import make_config
    from visionpad.datasets import AdjacentFrameDataset, collate

    tiny = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
            "vel_hidden=8", "gs_hidden=16"]
    batch = collate([next(iter(AdjacentFrameDataset(str(shards), shuffle=False, offsets=(1,))))])
    res = {}
    for be in ("torch", "cpp"):
        torch.manual_seed(0)
        m = build.pretrain_model(make_config("cpu-tiny", tiny + [f"raster_backend={be}"])).eval()
        o = m(batch)
        (o["color"].mean() + o["expected_depth"].mean() * 1e-2 + o["warped_color"].mean()).backward()
        res[be] = (o, {n: p.grad for n, p in m.named_parameters() if p.grad is not None})
    (ot, gt), (oc, gc) = res["torch"], res["cpp"]
    for k in ("color", "depth", "alpha", "warped_color"):
        torch.testing.assert_close(oc[k], ot[k], rtol=1e-4, atol=1e-5)
    assert gt.keys() == gc.keys()
    for n in gt:
        torch.testing.assert_close(gc[n], gt[n], rtol=1e-3, atol=1e-6, msg=n)
