"""The velocity warp: axis order, metric normalisation and gradients (the public code's three bugs)."""

import numpy as np
import pytest
import torch

from visionpad.geometry.voxels import metric_to_grid_sample, voxel_centres, warp_volume

LO, HI, DIMS = (-8.0, -6.0, -1.0), (8.0, 6.0, 3.0), (16, 12, 4)  # voxel 1 x 1 x 1 m


def _vol(seed=0, C=3):
    return torch.randn(1, C, *DIMS, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _shift(v, k, dim):
    out = torch.zeros_like(v)
    src = [slice(None)] * 5
    dst = [slice(None)] * 5
    if k >= 0:
        src[dim], dst[dim] = slice(0, v.shape[dim] - k), slice(k, None)
    else:
        src[dim], dst[dim] = slice(-k, None), slice(0, v.shape[dim] + k)
    out[tuple(dst)] = v[tuple(src)]
    return out


@pytest.mark.parametrize("axis,k", [(0, 1), (0, 3), (0, -2), (1, 2), (1, -1)])
def test_integer_flow_moves_k_cells(axis, k):
    vol = _vol()
    dt = 0.1
    vel = torch.zeros(1, 2, *DIMS, dtype=torch.float64)
    vel[:, axis] = k * 1.0 / dt  # k voxels of 1 m in dt seconds
    out = warp_volume(vol, vel, torch.eye(4, dtype=torch.float64)[None], torch.tensor([dt], dtype=torch.float64), LO, HI)
    expected = _shift(vol, k, 2 + axis)
    torch.testing.assert_close(out, expected, atol=1e-9, rtol=0)
    assert not torch.allclose(out, _shift(vol, k, 4 - axis if axis == 0 else 2))  # not along another axis


def test_fractional_flow_has_velocity_gradient():
    vol = _vol()
    vel = torch.full((1, 2, *DIMS), 0.37 / 0.1, dtype=torch.float64, requires_grad=True)
    out = warp_volume(vol, vel, torch.eye(4, dtype=torch.float64)[None], torch.tensor([0.1], dtype=torch.float64), LO, HI)
    (out * torch.randn_like(out)).sum().backward()
    assert vel.grad.abs().sum() > 0
    assert torch.autograd.gradcheck(
        lambda v: warp_volume(vol, v, torch.eye(4, dtype=torch.float64)[None], torch.tensor([0.1], dtype=torch.float64), LO, HI),
        (vel.detach()[..., :3, :3, :2].clone().requires_grad_(True) if False else vel.detach().clone().requires_grad_(True),),
        eps=1e-6, atol=1e-5, nondet_tol=0.0, fast_mode=True)


def _trilinear_reference(vol, p):
    """Brute force: metric point -> fractional voxel index -> 8-neighbour weights (zeros outside)."""
    C = vol.shape[1]
    size = [(h - l) / n for l, h, n in zip(LO, HI, DIMS)]
    f = [(p[i] - LO[i]) / size[i] - 0.5 for i in range(3)]
    i0 = [int(np.floor(x)) for x in f]
    out = np.zeros(C)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                idx = (i0[0] + dx, i0[1] + dy, i0[2] + dz)
                w = np.prod([1 - abs(f[a] - idx[a]) for a in range(3)])
                if all(0 <= idx[a] < DIMS[a] for a in range(3)):
                    out += w * vol[0, :, idx[0], idx[1], idx[2]].numpy()
    return out


def test_ego_motion_only_warp_matches_revoxelising():
    vol = _vol(1)
    yaw, t = 0.2, np.array([1.3, -0.4, 0.1])
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    T[:3, 3] = torch.tensor(t)
    out = warp_volume(vol, torch.zeros(1, 2, *DIMS, dtype=torch.float64), T[None], torch.tensor([0.1], dtype=torch.float64),
                      LO, HI)
    q = voxel_centres(LO, HI, DIMS, dtype=torch.float64)
    rng = np.random.default_rng(0)
    for _ in range(40):
        i, j, k = rng.integers(0, DIMS[0]), rng.integers(0, DIMS[1]), rng.integers(0, DIMS[2])
        p = (T[:3, :3] @ q[i, j, k] + T[:3, 3]).numpy()
        np.testing.assert_allclose(out[0, :, i, j, k].numpy(), _trilinear_reference(vol, p), atol=1e-9)


def test_normalisation_faces_and_centres():
    g = metric_to_grid_sample(torch.tensor([[LO[0], LO[1], LO[2]], [HI[0], HI[1], HI[2]]]), LO, HI)
    torch.testing.assert_close(g, torch.tensor([[-1.0, -1, -1], [1, 1, 1]]))
    c = voxel_centres(LO, HI, DIMS)
    assert c[0, 0, 0].tolist() == [-7.5, -5.5, -0.5] and c[-1, -1, -1].tolist() == [7.5, 5.5, 2.5]
