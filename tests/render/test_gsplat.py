"""backend="gsplat" against the pure-PyTorch rasterizer (the definition), and our projection against gsplat's own
PyTorch reference of its projection kernel (the conventions the gsplat backend relies on).

The parity tests need CUDA and gsplat and skip elsewhere; the projection comparison needs only gsplat (CPU)."""

import importlib.util

import pytest
import torch

from visionpad.render import backends, compiled, rasterize
from visionpad.render._torch_impl import project as torch_project

from tests.render.helpers import random_scene

has_gsplat = importlib.util.find_spec("gsplat") is not None
needs_gsplat = pytest.mark.skipif(not has_gsplat, reason="gsplat is not installed")
needs_cuda_gsplat = pytest.mark.skipif(not (has_gsplat and torch.cuda.is_available()), reason="needs CUDA and gsplat")


@needs_gsplat
@pytest.mark.parametrize("use_compiled", [False, True])
def test_projection_equals_gsplats_reference(use_compiled):
    """Means2d, conics and depths of every pair, and their gradients, equal those of gsplat's PyTorch reference of
    its fused projection kernel (gsplat/cuda/_torch_impl.py), on cameras whose FOV clamp is exercised."""
    if use_compiled and compiled.extension() is None:
        pytest.skip("the compiled CPU path cannot be built here")
    from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci

    means, quats, scales, opac, colors, viewmats, Ks, W, H = random_scene(4, N=40, V=3, W=20, H=14)
    means = means.clone()
    means[:3] = torch.tensor([[9.0, 0.0, 0.5], [0.0, 9.0, -0.5], [-9.0, 1.0, 0.0]], dtype=means.dtype)
    g = torch.Generator().manual_seed(0)
    w = [torch.randn(3, 40, k, generator=g, dtype=means.dtype) for k in (2, 3, 1)]
    ours_p = [t.clone().requires_grad_(True) for t in (means, quats, scales)]
    project = compiled.project if use_compiled else torch_project
    pr = project(ours_p[0][None], ours_p[1][None], ours_p[2][None], opac[None], colors[None], viewmats[None], Ks[None],
                 W, H, 0.2, 50.0)
    ref_p = [t.clone().requires_grad_(True) for t in (means, quats, scales)]
    covars, _ = _quat_scale_to_covar_preci(ref_p[1], ref_p[2], compute_preci=False)
    _, m2d, depths, conics, _ = _fully_fused_projection(ref_p[0], covars, viewmats, Ks, W, H, eps2d=0.3,
                                                        near_plane=0.2, far_plane=50.0)   # [V, N, *]
    # our pairs: (Gaussian, camera) with near < z < far, Gaussian-major; every Gaussian is usable in this scene
    assert pr.gaussians_kept == 40
    gi, vi = torch.nonzero(((depths > 0.2) & (depths < 50.0)).T, as_tuple=True)
    assert torch.equal(pr.v, vi) and gi.numel() < 120    # some pairs are behind a camera
    torch.testing.assert_close(pr.m2d, m2d[vi, gi], atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(pr.conic, conics[vi, gi], atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(pr.feat[:, -1], depths[vi, gi], atol=1e-12, rtol=0)
    loss_ours = (pr.m2d * w[0][vi, gi]).sum() + (pr.conic * w[1][vi, gi]).sum() + (pr.feat[:, -1:] * w[2][vi, gi]).sum()
    loss_ref = (m2d[vi, gi] * w[0][vi, gi]).sum() + (conics[vi, gi] * w[1][vi, gi]).sum() + \
        (depths[vi, gi, None] * w[2][vi, gi]).sum()
    for a, b, name in zip(torch.autograd.grad(loss_ours, ours_p), torch.autograd.grad(loss_ref, ref_p),
                          ("means", "quats", "scales")):
        assert b.abs().max() > 0, name
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-8, msg=name)
    # the clamp was exercised: a mean beyond the field of view + 30 %
    u = (m2d[vi, gi] - Ks[vi, :2, 2]) / torch.stack([Ks[vi, 0, 0], Ks[vi, 1, 1]], -1)
    assert (u[:, 0].abs() > 1.3 * 0.5 * W / Ks[vi, 0, 0]).any()


def test_gsplat_backend_is_refused_off_cuda_and_auto_never_picks_it_on_cpu(monkeypatch):
    scene = random_scene(0, N=6, dtype=torch.float32)
    with pytest.raises(backends.BackendUnavailable, match="backend 'gsplat' runs on CUDA tensors only"):
        rasterize(*scene, backend="gsplat")
    monkeypatch.delenv("VISIONPAD_RASTER_BACKEND", raising=False)
    assert backends.resolve("auto", torch.device("cpu")) in ("cpp", "torch")
    with pytest.raises(backends.BackendUnavailable, match="float32 only"):
        backends.resolve("gsplat", torch.device("cuda"), torch.float64)


def _cuda(scene):
    return [t.cuda() if isinstance(t, torch.Tensor) else t for t in scene]


def _parity(scene, bg=False):
    means, quats, scales, opac, colors, viewmats, Ks, W, H = _cuda(scene)
    D = colors.shape[-1]
    g = torch.Generator().manual_seed(1)
    backgrounds = torch.rand(*viewmats.shape[:-2], D, generator=g).cuda() if bg else None
    wc, wd, wa = (torch.rand(*viewmats.shape[:-2], H, W, k, generator=g).cuda() for k in (D, 1, 1))
    res = {}
    for be in ("torch", "gsplat"):
        params = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, colors)]
        out = rasterize(*params, viewmats, Ks, W, H, backgrounds=backgrounds, tile_size=16, backend=be)
        loss = (out.color * wc).sum() + (out.depth * wd).sum() + (out.alpha * wa).sum()
        res[be] = (out, torch.autograd.grad(loss, params))
    (ot, gt), (og, gg) = res["torch"], res["gsplat"]
    assert ot.alpha.max() > 0.5
    for a, b, name in zip(og, ot, ("color", "depth", "alpha")):
        torch.testing.assert_close(a, b, atol=2e-5, rtol=1e-4, msg=name)
    for a, b, name in zip(gg, gt, ("means", "quats", "scales", "opacities", "colors")):
        assert b.abs().max() > 0, name
        torch.testing.assert_close(a, b, atol=1e-4 * b.abs().max().item(), rtol=1e-3, msg=name)


@needs_cuda_gsplat
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gsplat_matches_pytorch_on_cuda(seed):
    # opacities <= 0.95 (random_scene): alpha never reaches either clamp (0.99 here, 0.999 in gsplat)
    _parity(random_scene(seed, N=40, V=3, W=40, H=24, dtype=torch.float32), bg=seed == 1)


@needs_cuda_gsplat
def test_gsplat_matches_pytorch_on_cuda_batched_dense_and_with_skipped_gaussians():
    _parity(random_scene(5, N=30, V=2, W=24, H=16, batch=(2,), dtype=torch.float32), bg=True)
    means, quats, scales, opac, colors, viewmats, Ks, W, H = random_scene(8, N=80, V=1, W=32, H=20,
                                                                           dtype=torch.float32)
    opac = torch.full_like(opac, 0.98)       # dense: rays stop at the transmittance threshold
    scales, quats, colors = scales + 0.3, quats.clone(), colors.clone()
    quats[3] = 0.0                            # a zero quaternion: the identity rotation in both
    colors[4, 1] = float("nan")               # skipped by both, zero gradient
    opac[5] = 1e-3                            # below one 8-bit level: skipped
    _parity((means * 0.3, quats, scales, opac, colors, viewmats, Ks, W, H))


@needs_cuda_gsplat
def test_auto_picks_gsplat_on_cuda(monkeypatch):
    monkeypatch.delenv("VISIONPAD_RASTER_BACKEND", raising=False)
    assert backends.resolve("auto", torch.device("cuda")) == "gsplat"
    assert backends.resolve("auto", torch.device("cuda"), torch.float64) == "torch"
