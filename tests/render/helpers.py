import math

import torch


def look_at_viewmat(eye, target, dtype):
    """world->camera (OpenCV: x right, y down, z forward) looking from eye to target, world z up."""
    eye, target = torch.tensor(eye, dtype=dtype), torch.tensor(target, dtype=dtype)
    z = target - eye
    z = z / z.norm()
    up = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    x = torch.linalg.cross(z, -up)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])  # rows: camera axes in world
    T = torch.eye(4, dtype=dtype)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def random_scene(seed, N=20, V=2, W=16, H=12, D=3, dtype=torch.float64, batch=(), ties=False):
    g = torch.Generator().manual_seed(seed)
    shp = tuple(batch)
    means = torch.randn(*shp, N, 3, generator=g, dtype=dtype) * 0.8
    if ties:  # vertical columns of identical camera depth for a level camera
        means[..., 1::2, :2] = means[..., 0::2, :2][..., : means[..., 1::2, :].shape[-2], :]
    quats = torch.randn(*shp, N, 4, generator=g, dtype=dtype)
    scales = torch.rand(*shp, N, 3, generator=g, dtype=dtype) * 0.3 + 0.05
    opac = torch.rand(*shp, N, generator=g, dtype=dtype) * 0.9 + 0.05
    colors = torch.rand(*shp, N, D, generator=g, dtype=dtype)
    views, Ks = [], []
    for v in range(V):
        ang = 2 * math.pi * v / max(V, 1) + 0.3
        eye = [4.0 * math.cos(ang), 4.0 * math.sin(ang), 0.0 if ties else 0.5]
        views.append(look_at_viewmat(eye, [0.0, 0.0, 0.0], dtype))
        f = 0.9 * W
        Ks.append(torch.tensor([[f, 0, W / 2 + 0.3 * v], [0, f * 1.02, H / 2 - 0.2], [0, 0, 1]], dtype=dtype))
    viewmats = torch.stack(views).expand(*shp, V, 4, 4).clone()
    Ks = torch.stack(Ks).expand(*shp, V, 3, 3).clone()
    return means, quats, scales, opac, colors, viewmats, Ks, W, H
