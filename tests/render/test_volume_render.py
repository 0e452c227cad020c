"""The volume arm's renderer (render.volume, model.volume_field) against brute-force loops and analytic cases."""

from __future__ import annotations

import torch

from visionpad.model.volume_field import VolumeField
from visionpad.render import reference
from visionpad.render.volume import composite, importance_samples, neus_alpha, ray_box, uniform_samples

LO, HI = (-4.0, -3.0, -1.0), (4.0, 3.0, 2.0)


def test_compositing_matches_the_loop_forward_and_backward():
    g = torch.Generator().manual_seed(0)
    R, n = 5, 12
    sdf = torch.randn(R, n, generator=g, dtype=torch.float64).cumsum(1).neg().requires_grad_()
    color = torch.rand(R, n - 1, 3, generator=g, dtype=torch.float64, requires_grad=True)
    t = torch.sort(torch.rand(R, n, generator=g, dtype=torch.float64) * 20, 1).values.requires_grad_()
    inv_s = 3.0
    c1, d1, a1, _ = composite(neus_alpha(sdf, inv_s), color, 0.5 * (t[:, 1:] + t[:, :-1]))
    c2, d2, a2 = reference.volume_render_loop(sdf, color, t, inv_s)
    for x, y in ((c1, c2), (d1, d2), (a1, a2)):
        torch.testing.assert_close(x, y)
    w = torch.rand(R, 5, generator=g, dtype=torch.float64)
    loss = lambda c, d, a: (c * w[:, :3]).sum() + (d * w[:, 3]).sum() + (a * w[:, 4]).sum()  # noqa: E731
    g1 = torch.autograd.grad(loss(c1, d1, a1), (sdf, color, t))
    g2 = torch.autograd.grad(loss(c2, d2, a2), (sdf, color, t))
    for x, y in zip(g1, g2):
        torch.testing.assert_close(x, y)
    assert a1.min() > 0 and a1.max() <= 1 + 1e-12


def test_a_plane_is_rendered_at_its_depth():
    """SDF of a wall at depth D along +z: composited depth D (up to NeuS's eps, which adds 1e-5 opacity to each of
    the ~350 intervals before the wall, and half an interval), opacity 1, colour = opacity."""
    D = 7.3
    t = uniform_samples(torch.full((4,), 0.5, dtype=torch.float64), torch.full((4,), 20.0, dtype=torch.float64), 1000)
    for inv_s, tol in ((50.0, 0.03), (500.0, 0.03)):
        color = torch.ones(4, t.shape[1] - 1, 3, dtype=torch.float64)
        c, d, a, _ = composite(neus_alpha(D - t, inv_s), color, 0.5 * (t[:, 1:] + t[:, :-1]))
        assert (a - 1).abs().max() < 1e-3
        assert ((d / a) - D).abs().max() < tol
        torch.testing.assert_close(c, a[:, None].expand(-1, 3))


def test_ray_box_matches_marching():
    g = torch.Generator().manual_seed(1)
    o = torch.rand(200, 3, generator=g, dtype=torch.float64) * 12 - 6
    d = torch.randn(200, 3, generator=g, dtype=torch.float64)
    d = d / d[:, 2:].abs().clamp_min(0.2)
    t_in, t_out, hit = ray_box(o, d, LO, HI, 0.1, 30.0)
    ts = torch.linspace(0.1, 30.0, 30000, dtype=torch.float64)
    lo, hi = torch.tensor(LO, dtype=torch.float64), torch.tensor(HI, dtype=torch.float64)
    for r in range(200):
        p = o[r] + d[r] * ts[:, None]
        inside = ((p >= lo) & (p <= hi)).all(1)
        assert bool(inside.any()) == bool(hit[r]), r
        if inside.any():
            step = float(ts[1] - ts[0])
            assert abs(float(ts[inside][0] - t_in[r])) < 2 * step and abs(float(ts[inside][-1] - t_out[r])) < 2 * step


def test_importance_samples_follow_the_weights():
    t = torch.linspace(0, 10, 11).expand(3, 11).contiguous()
    w = torch.zeros(3, 10)
    w[0, 4] = 1.0                     # all mass in [4, 5]
    w[1, 1], w[1, 7] = 1.0, 3.0        # a quarter in [1, 2], three quarters in [7, 8]
    s = importance_samples(t, w, 40)
    assert ((s[0] >= 4) & (s[0] <= 5)).float().mean() > 0.99
    assert abs(((s[1] >= 7) & (s[1] <= 8)).float().mean() - 0.75) < 0.05
    assert torch.all(s[2] >= 0) and torch.all(s[2] <= 10)  # no weight: spread over the ray
    assert s[2].std() > 2.0


def test_field_samples_the_volume_at_voxel_centres_trilinearly():
    torch.manual_seed(0)
    vol = torch.randn(4, 5, 6, 3, dtype=torch.float64)
    field = VolumeField(4, LO, HI).double()
    g = torch.Generator().manual_seed(2)
    pts = torch.rand(40, 3, generator=g, dtype=torch.float64) * (torch.tensor(HI) - torch.tensor(LO)).double() + \
        torch.tensor(LO, dtype=torch.float64)
    got = field.sample(vol[None], pts[None])[0]
    want = reference.trilinear_loop(vol, pts, LO, HI)
    torch.testing.assert_close(got, want)


def test_field_render_rays_agrees_with_the_loop_on_its_own_samples():
    """The field's whole ray render (box clip, samples, SDF and colour MLPs) equals the loop compositing of the same
    field's SDF and colour at the same points, forward and the gradient to the volume."""
    torch.manual_seed(0)
    field = VolumeField(4, LO, HI, field_channels=6).double()
    vol = torch.randn(1, 4, 5, 6, 3, dtype=torch.float64, requires_grad=True)
    o = torch.zeros(6, 3, dtype=torch.float64)
    d = torch.tensor([[1, 0.2, 0.1], [0.5, -0.4, 0.05], [-1, 0.3, 0.0], [0.1, 1, 0.2], [0.3, 0.3, -0.3],
                      [1, 1, 1]], dtype=torch.float64)
    feat = field.features(vol)
    c, z, a = field.render_rays(feat, o, d, 0.1, 50.0, 16, 0)
    t_in, t_out, hit = ray_box(o, d, field.grid_min.double(), field.grid_max.double(), 0.1, 50.0)
    t = uniform_samples(t_in, t_out, 16)
    sdf, rgb = field.query(feat, o[:, None] + d[:, None] * t[..., None], d)
    c2, z2, a2 = reference.volume_render_loop(sdf, rgb[:, :-1], t, float(field.inv_s().detach()))
    torch.testing.assert_close(c, c2)
    torch.testing.assert_close(z, z2)
    torch.testing.assert_close(a, a2)
    g1 = torch.autograd.grad((c.sum() + z.sum() + a.sum()), vol, retain_graph=True)[0]
    g2 = torch.autograd.grad((c2.sum() + z2.sum() + a2.sum()), vol)[0]
    torch.testing.assert_close(g1, g2)
    assert g1.abs().sum() > 0


def test_importance_path_equals_rendering_the_merged_samples_directly():
    """With importance samples the field reuses the coarse features (one grid_sample of the uniform points): the
    same colour, depth and volume gradient as sampling the sorted union of points afresh."""
    torch.manual_seed(1)
    field = VolumeField(4, LO, HI, field_channels=6).double()
    vol = torch.randn(1, 4, 5, 6, 3, dtype=torch.float64, requires_grad=True)
    o = torch.tensor([[0.5, -0.2, 0.3]], dtype=torch.float64).expand(4, 3)
    d = torch.tensor([[1, 0.2, 0.1], [0.5, -0.4, 0.05], [-1, 0.3, 0.0], [0.1, 1, 0.2]], dtype=torch.float64)
    feat = field.features(vol)
    c, z, a = field.render_rays(feat, o, d, 0.1, 50.0, 12, 6)
    t_in, t_out, hit = ray_box(o, d, field.grid_min.double(), field.grid_max.double(), 0.1, 50.0)
    t = uniform_samples(t_in, t_out, 12)
    with torch.no_grad():
        sdf_c, _ = field.query(feat, o[:, None] + d[:, None] * t[..., None])
        w = composite(neus_alpha(sdf_c, field.inv_s()), torch.zeros(4, 11, 3, dtype=torch.float64),
                      0.5 * (t[:, 1:] + t[:, :-1]))[3]
    t = torch.sort(torch.cat([t, importance_samples(t, w, 6)], 1), 1).values
    sdf, rgb = field.query(feat, o[:, None] + d[:, None] * t[..., None], d)
    c2, z2, a2 = reference.volume_render_loop(sdf, rgb[:, :-1], t, float(field.inv_s().detach()))
    for x, y in ((c, c2), (z, z2), (a, a2)):
        torch.testing.assert_close(x, y)
    g1 = torch.autograd.grad(c.sum() + z.sum(), vol, retain_graph=True)[0]
    g2 = torch.autograd.grad(c2.sum() + z2.sum(), vol)[0]
    torch.testing.assert_close(g1, g2)
