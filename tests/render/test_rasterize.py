"""The fast rasterizer against the brute-force reference, gradients, gradcheck, degenerate inputs: every test
runs with the PyTorch path (the definition) and with the compiled CPU path (skipped where it cannot
be built)."""

import pytest
import torch

from visionpad.render import expected_depth, rasterize
from visionpad.render.constants import MAX_ALPHA
from visionpad.render._torch_impl import CHUNK_BUCKETS, _chunk_alpha, composite_chunk
from visionpad.render.reference import composite_chunk_autograd, rasterize_with, render_reference

from tests.render.helpers import random_scene


@pytest.fixture(autouse=True, params=["torch", "cpp"])
def backend(request, monkeypatch):
    if request.param == "cpp":
        from visionpad.render import compiled

        if compiled.extension() is None:
            pytest.skip("the compiled CPU path cannot be built here")
    monkeypatch.setenv("VISIONPAD_RASTER_BACKEND", request.param)
    return request.param


def _compare(scene, bg=False, tile=4, chunk=5, atol=1e-10):
    means, quats, scales, opac, colors, viewmats, Ks, W, H = scene
    D = colors.shape[-1]
    backgrounds = torch.rand(*viewmats.shape[:-2], D, dtype=means.dtype) if bg else None
    fast = rasterize(means, quats, scales, opac, colors, viewmats, Ks, W, H, backgrounds=backgrounds,
                     tile_size=tile, chunk=chunk)
    ref = render_reference(means, quats, scales, opac, colors, viewmats, Ks, W, H, backgrounds=backgrounds)
    for a, b, name in zip(fast, ref, ("color", "depth", "alpha")):
        assert a.shape == b.shape, name
        torch.testing.assert_close(a, b, atol=atol, rtol=0, msg=name)
    return fast


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("tile,chunk", [(4, 5), (8, 32), (3, 1)])
def test_matches_reference_float64(seed, tile, chunk):
    out = _compare(random_scene(seed, N=25, V=2, W=17, H=11), bg=seed == 1, tile=tile, chunk=chunk)
    assert out.alpha.max() > 0.5  # the scene is actually visible


def test_matches_reference_batched_and_with_background():
    _compare(random_scene(5, N=15, V=3, W=12, H=9, batch=(2,)), bg=True)
    _compare(random_scene(6, N=10, V=1, W=9, H=7, batch=(1, 2)), bg=False)


def test_matches_reference_float32():
    _compare(random_scene(7, N=30, V=2, W=16, H=12, dtype=torch.float32), atol=2e-5)


def test_dense_scene_hits_transmittance_stop():
    """Many opaque Gaussians: rays terminate; the exact stop rule must match the reference."""
    means, quats, scales, opac, colors, viewmats, Ks, W, H = random_scene(8, N=60, V=1, W=10, H=8)
    opac = torch.full_like(opac, 0.99)
    scales = scales + 0.4
    out = _compare((means * 0.3, quats, scales, opac, colors, viewmats, Ks, W, H), chunk=4)
    assert out.alpha.max() > 1 - 2e-4


def test_gradients_match_reference():
    scene = random_scene(9, N=12, V=2, W=10, H=8)
    means, quats, scales, opac, colors, viewmats, Ks, W, H = scene
    params = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, colors)]
    g = torch.Generator().manual_seed(0)
    wc, wd, wa = (torch.rand(2, H, W, k, generator=g, dtype=torch.float64) for k in (3, 1, 1))

    def loss(fn):
        c, d, a = fn(*params, viewmats, Ks, W, H)
        return (c * wc).sum() + (d * wd).sum() + (a * wa).sum()

    gf = torch.autograd.grad(loss(lambda *a: rasterize(*a, tile_size=4, chunk=3)), params)
    gr = torch.autograd.grad(loss(render_reference), params)
    for a, b, name in zip(gf, gr, ("means", "quats", "scales", "opacities", "colors")):
        assert b.abs().max() > 0, name
        torch.testing.assert_close(a, b, atol=1e-8, rtol=1e-6, msg=name)


def _chunk_inputs(seed, t=6, K=9, P=16, F=4):
    """A random chunk with every branch of the compositing: clamped alphas (opacity near 1 at the
    centre), rays stopped by the transmittance threshold, rays done before the chunk, padded slots."""
    g = torch.Generator().manual_seed(seed)
    d = torch.float64
    pix = torch.rand(t, P, 2, generator=g, dtype=d) * 4
    m2d = torch.rand(t, K, 2, generator=g, dtype=d) * 4
    A = torch.rand(t, K, 2, 2, generator=g, dtype=d)
    cov = A @ A.transpose(-1, -2) + 0.5 * torch.eye(2, dtype=d)
    inv = torch.linalg.inv(cov)
    conic = torch.stack([inv[..., 0, 0], inv[..., 0, 1], inv[..., 1, 1]], -1)
    opac = torch.rand(t, K, generator=g, dtype=d) * 0.9 + 0.05
    opac[:, ::3] = 0.9995
    pix[:, 0] = m2d[:, 0]                       # a pixel on Gaussian 0's mean: alpha 0.9995 clamped to MAX_ALPHA
    feat = torch.rand(t, K, F, generator=g, dtype=d)
    valid = torch.rand(t, K, generator=g) < 0.85
    valid[:, 0] = True
    T_in = torch.rand(t, P, generator=g, dtype=d) * 0.9 + 0.05
    T_in[0, :4] = 3e-4                          # almost opaque already: stops inside this chunk
    done = torch.rand(t, P, generator=g) < 0.15
    return m2d, conic, opac, feat, valid, pix, T_in, done


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_chunk_analytic_backward_matches_autograd(seed):
    m2d, conic, opac, feat, valid, pix, T_in, done = _chunk_inputs(seed)
    diff = [x.clone().requires_grad_(True) for x in (m2d, conic, opac, feat, T_in)]
    g = torch.Generator().manual_seed(100 + seed)
    w_acc = torch.randn(T_in.shape[0], T_in.shape[1], feat.shape[-1], generator=g, dtype=torch.float64)
    w_T = torch.randn(T_in.shape, generator=g, dtype=torch.float64)

    def loss(fn):
        acc, T_out, done_out = fn()
        return (acc * w_acc).sum() + (T_out * w_T).sum(), done_out

    la, done_a = loss(lambda: composite_chunk(*diff[:4], valid, pix, diff[4], done))
    lr, done_r = loss(lambda: composite_chunk_autograd(*diff[:4], valid, pix, diff[4], done))
    assert torch.equal(done_a, done_r) and (done_a & ~done).any()  # some ray stopped in this chunk
    torch.testing.assert_close(la, lr, atol=1e-12, rtol=0)
    ga = torch.autograd.grad(la, diff)
    gr = torch.autograd.grad(lr, diff)
    for a, b, name in zip(ga, gr, ("m2d", "conic", "opac", "feat", "T_in")):
        assert b.abs().max() > 0, name
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8, msg=name)
    raw = _chunk_alpha(m2d, conic, opac, valid, pix)[3]
    assert (raw > MAX_ALPHA).any()  # the clamp branch was exercised


@pytest.mark.parametrize("mode,buckets", [("checkpoint", True), ("autograd", True), ("checkpoint", False)])
def test_chunk_backwards_and_buckets_agree_on_a_dense_scene(mode, buckets):
    """The default loop (tile buckets, analytic backward) against the other backwards and against the
    previous loop (one fixed chunk, checkpoint + autograd): same images, same gradients."""
    means, quats, scales, opac, colors, viewmats, Ks, W, H = random_scene(8, N=60, V=1, W=10, H=8)
    dense = (means * 0.3, quats, scales + 0.4, torch.full_like(opac, 0.99), colors)  # rays stop
    *sparse, viewmats2, Ks2, W2, H2 = random_scene(9, N=30, V=2, W=24, H=16)        # short and long tile lists
    for scene, viewmats, Ks, W, H, short_lists in ((dense, viewmats, Ks, W, H, False),
                                                    (tuple(sparse), viewmats2, Ks2, W2, H2, True)):
        _check_loops_agree(scene, viewmats, Ks, W, H, mode, buckets, short_lists)
    assert CHUNK_BUCKETS == (2, 4, 8, 16)  # the oracle's bucket sizes are the rasterizer's


def _check_loops_agree(scene, viewmats, Ks, W, H, mode, buckets, short_lists):
    g = torch.Generator().manual_seed(1)
    V = viewmats.shape[0]
    wc, wd, wa = (torch.rand(V, H, W, k, generator=g, dtype=torch.float64) for k in (3, 1, 1))

    def run(**kw):
        params = [t.clone().requires_grad_(True) for t in scene]
        out = rasterize_with(*params, viewmats, Ks, W, H, tile_size=4, chunk=32, **kw) if kw else \
            rasterize(*params, viewmats, Ks, W, H, tile_size=4, chunk=32)
        c, d, a = out
        return out, torch.autograd.grad((c * wc).sum() + (d * wd).sum() + (a * wa).sum(), params), out.counts

    out_a, grad_a, st_a = run()
    out_b, grad_b, st_b = run(chunk_backward=mode, tile_buckets=buckets)
    for a, b, name in zip(out_a, out_b, ("color", "depth", "alpha")):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0, msg=name)
    for a, b, name in zip(grad_a, grad_b, ("means", "quats", "scales", "opacities", "colors")):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8, msg=name)
    assert st_a.tile_intersections == st_b.tile_intersections and st_a.visible_pairs == st_b.visible_pairs
    if not buckets and short_lists:  # bucketing evaluates fewer padded pairs for the same image
        assert st_a.evaluated_pairs < st_b.evaluated_pairs


def test_gradcheck_float64():
    means, quats, scales, opac, colors, viewmats, Ks, W, H = random_scene(10, N=4, V=1, W=6, H=5)
    scales = scales + 0.3

    def f(m, q, s, o, c):
        out = rasterize(m, q, s, o, c, viewmats, Ks, W, H, tile_size=4, chunk=2)
        return out.color, out.depth, out.alpha

    assert torch.autograd.gradcheck(f, tuple(t.clone().requires_grad_(True) for t in (means, quats, scales, opac, colors)),
                                    eps=1e-6, atol=1e-5)


def test_opacity_filter_removes_before_projection():
    means, quats, scales, opac, colors, viewmats, Ks, W, H = random_scene(11, N=20, V=1, W=12, H=9)
    opac2 = opac.clone()
    opac2[::2] = -0.5
    out = rasterize(means, quats, scales, opac2, colors, viewmats, Ks, W, H)
    keep = opac2 > 0
    ref = rasterize(means[keep], quats[keep], scales[keep], opac2[keep], colors[keep], viewmats, Ks, W, H)
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    # a removed Gaussian gets exactly zero gradient (not a masked-but-present one)
    m = means.clone().requires_grad_(True)
    rasterize(m, quats, scales, opac2, colors, viewmats, Ks, W, H).color.sum().backward()
    assert (m.grad[~keep] == 0).all() and (m.grad[keep] != 0).any()


def test_degenerate_inputs_finite():
    means, quats, scales, opac, colors, viewmats, Ks, W, H = random_scene(12, N=8, V=1, W=8, H=6)
    cam_pos = -viewmats[0, :3, :3].T @ viewmats[0, :3, 3]
    means = means.clone()
    means[0] = cam_pos                      # z = 0 in the camera
    means[1] = cam_pos - 2 * viewmats[0, 2, :3]  # behind the camera
    scales = scales.clone()
    scales[2] = 0                           # zero scale
    quats = quats.clone()
    quats[3] = 0                            # zero quaternion
    opac = opac.clone()
    opac[4] = 1.0                           # opacity 1
    means[6] = means[5]                     # exactly on top of each other
    quats[6], scales[6] = quats[5], scales[5]
    params = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, colors)]
    out = rasterize(*params, viewmats, Ks, W, H)
    ref = render_reference(means, quats, scales, opac, colors, viewmats, Ks, W, H)
    for a, b in zip(out, ref):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a.detach(), b, atol=1e-10, rtol=0)
    (out.color.sum() + out.depth.sum() + out.alpha.sum()).backward()
    for p in params:
        assert torch.isfinite(p.grad).all()


def test_equal_depth_ties_are_stable():
    _compare(random_scene(13, N=16, V=1, W=12, H=10, ties=True), chunk=3)


def test_expected_depth_of_a_single_opaque_splat():
    dt = torch.float64
    means = torch.tensor([[0.0, 0.0, 5.0]], dtype=dt)
    out = rasterize(means, torch.tensor([[1.0, 0, 0, 0]], dtype=dt), torch.full((1, 3), 2.0, dtype=dt),
                    torch.tensor([0.99], dtype=dt), torch.ones(1, 3, dtype=dt), torch.eye(4, dtype=dt)[None],
                    torch.tensor([[[10.0, 0, 4.0], [0, 10.0, 4.0], [0, 0, 1]]], dtype=dt), 8, 8)
    ed = expected_depth(out.depth, out.alpha)
    torch.testing.assert_close(ed[out.alpha > 0.01], torch.full_like(ed[out.alpha > 0.01], 5.0))


def test_input_validation_messages():
    means, quats, scales, opac, colors, viewmats, Ks, W, H = random_scene(14, N=5, V=1)
    with pytest.raises(ValueError, match="quats must have shape"):
        rasterize(means, quats[:, :3], scales, opac, colors, viewmats, Ks, W, H)
    with pytest.raises(ValueError, match="dtype"):
        rasterize(means, quats.float(), scales, opac, colors, viewmats, Ks, W, H)
    with pytest.raises(ValueError, match="Ks must have shape"):
        rasterize(means, quats, scales, opac, colors, viewmats, Ks[:, :2], W, H)
    with pytest.raises(ValueError, match="width and height"):
        rasterize(means, quats, scales, opac, colors, viewmats, Ks, 0, H)


def test_empty_scene():
    means, quats, scales, opac, colors, viewmats, Ks, W, H = random_scene(15, N=5, V=2)
    out = rasterize(means, quats, scales, -opac, colors, viewmats, Ks, W, H,
                    backgrounds=torch.full((2, 3), 0.25, dtype=torch.float64))
    assert (out.alpha == 0).all() and (out.color == 0.25).all() and (out.depth == 0).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    scene = random_scene(16, N=40, V=2, W=20, H=12, dtype=torch.float32)
    cpu = rasterize(*scene)
    gpu = rasterize(*[t.cuda() if isinstance(t, torch.Tensor) else t for t in scene])
    for a, b in zip(cpu, gpu):
        torch.testing.assert_close(a, b.cpu(), atol=1e-5, rtol=0)


@pytest.mark.parametrize("bad", ["nan_scale", "huge_scale", "nan_quat", "inf_opacity", "huge_colour", "nan_colour"])
def test_one_bad_gaussian_is_skipped_and_poisons_nothing(bad):
    means, quats, scales, opac, colors, viewmats, Ks, W, H = random_scene(3, N=12, V=2, W=16, H=12)
    params = [t.clone() for t in (means, quats, scales, opac, colors)]
    k = 5
    if bad == "nan_scale":
        params[2][k, 0] = float("nan")
    elif bad == "huge_scale":
        params[2][k] = 1e20
    elif bad == "nan_quat":
        params[1][k, 2] = float("nan")
    elif bad == "inf_opacity":
        params[3][k] = float("inf")
    elif bad == "huge_colour":
        params[4][k] = 1e38
    else:
        params[4][k, 1] = float("nan")
    p = [t.requires_grad_(True) for t in params]
    out = rasterize(*p, viewmats, Ks, W, H)
    keep = torch.arange(12) != k
    ref = rasterize(*(t[keep] for t in (means, quats, scales, opac, colors)), viewmats, Ks, W, H)
    for a, b in zip(out, ref):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    (out.color.sum() + out.depth.sum() + out.alpha.sum()).backward()
    for t in p:
        assert torch.isfinite(t.grad).all() and (t.grad[k] == 0).all()
