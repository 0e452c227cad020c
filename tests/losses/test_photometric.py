"""Photometric consistency on a pair rendered by the synthetic world's exact ray caster."""

import numpy as np
import pytest
import torch

import cv2

from visionpad.geometry.camera import scale_K
from visionpad.geometry.poses import invert_rigid_np, pose_matrix_np
from visionpad.losses.photometric import photometric_loss, ssim_box3
from visionpad.synth import raycast, world
from visionpad.synth.writer import _pixel_rays

W, H = 96, 54
K = np.array([[60.0, 0, 47.5], [0, 60.0, 26.5], [0, 0, 1]])
T_EC = pose_matrix_np([1.7, 0.0, 1.5], [0.5, -0.5, 0.5, -0.5])  # forward-looking


SS = 4  # supersampling: without anti-aliasing, texture aliasing (not geometry) dominates the error


def _render(scene, T_global_ego, T_ec=T_EC):
    T_gc = T_global_ego @ T_ec
    dirs = _pixel_rays(K, W, H) @ T_gc[:3, :3].T
    s, _, _, _ = raycast.cast(scene, 0.0, T_gc[:3, 3], dirs)
    depth = np.where(np.isfinite(s), s, 0).reshape(H, W)
    d_ss = _pixel_rays(scale_K(K, SS, SS), W * SS, H * SS) @ T_gc[:3, :3].T
    _, hit, loc, ax = raycast.cast(scene, 0.0, T_gc[:3, 3], d_ss)
    rgb = raycast.shade(scene, hit, loc, ax, d_ss).reshape(H * SS, W * SS, 3).astype(np.float32)
    rgb = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)
    return torch.tensor(rgb).permute(2, 0, 1), torch.tensor(depth, dtype=torch.float32)


@pytest.fixture(scope="module")
def pair():
    scene = world.make_scene(np.random.default_rng(4), 4.0, seed=4)
    scene.velocity[:] = 0  # a static world: photometric consistency is exact up to resampling
    xy, yaw = scene.ego_pose(1.0)
    T0 = pose_matrix_np([xy[0], xy[1], 0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    xy1, yaw1 = scene.ego_pose(1.12)
    T1 = pose_matrix_np([xy1[0], xy1[1], 0], [np.cos(yaw1 / 2), 0, 0, np.sin(yaw1 / 2)])
    tgt, depth = _render(scene, T0)
    src, _ = _render(scene, T1)
    T_src_tgt = invert_rigid_np(T1 @ T_EC) @ (T0 @ T_EC)
    return tgt, src, depth, torch.tensor(T_src_tgt, dtype=torch.float32)


def _loss(tgt, src, depth, T, automask=False):
    Kt = torch.tensor(K, dtype=torch.float32)[None]
    d = torch.where(depth > 0, depth, torch.full_like(depth, 1e3))[None, None]
    return photometric_loss(tgt[None], src[None, None], d, (depth > 0).float()[None, None], Kt, Kt[:, None],
                            T[None, None], torch.ones(1, 1, dtype=torch.bool), automask=automask)


def test_true_depth_gives_near_zero_and_scale_error_grows(pair):
    tgt, src, depth, T = pair
    losses = {s: float(_loss(tgt, src, depth * s, T)[0]) for s in (0.6, 0.8, 0.9, 1.0, 1.1, 1.25, 1.6)}
    base = float(_loss(tgt, src, depth, torch.eye(4))[0])  # assuming no motion
    assert losses[1.0] < 0.2 * base and losses[1.0] < 0.04
    assert losses[0.6] > losses[0.8] > losses[0.9] > losses[1.0]
    assert losses[1.6] > losses[1.25] > losses[1.1] > losses[1.0]


def test_static_camera_identity_branch_wins(pair):
    tgt, _, depth, _ = pair
    loss, diag = _loss(tgt, tgt.clone(), depth * 0.7, torch.eye(4), automask=True)
    assert diag["identity_won"] == 1.0 and float(loss) == 0.0


def test_ssim_box_matches_the_formula():
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(1, 1, 6, 7, generator=g, dtype=torch.float64), torch.rand(1, 1, 6, 7, generator=g, dtype=torch.float64)
    d = ssim_box3(x, y)
    xp = torch.nn.functional.pad(x, (1, 1, 1, 1), mode="reflect")
    yp = torch.nn.functional.pad(y, (1, 1, 1, 1), mode="reflect")
    i, j = 3, 4
    a, b = xp[0, 0, i:i + 3, j:j + 3].flatten(), yp[0, 0, i:i + 3, j:j + 3].flatten()
    mx, my = a.mean(), b.mean()
    sxx, syy, sxy = (a * a).mean() - mx ** 2, (b * b).mean() - my ** 2, (a * b).mean() - mx * my
    s = ((2 * mx * my + 1e-4) * (2 * sxy + 9e-4)) / ((mx ** 2 + my ** 2 + 1e-4) * (sxx + syy + 9e-4))
    assert float(d[0, 0, i, j]) == pytest.approx(float((1 - s) / 2), abs=1e-12)


def _yawed_camera(yaw_deg, lateral):
    """A forward camera rotated about the ego z axis by yaw_deg and shifted sideways."""
    a = np.deg2rad(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    T[1, 3] = lateral
    return T @ T_EC


def test_spatial_consistency_low_at_true_depth_and_grows_with_scale_error():
    from visionpad.config import make_config
    from visionpad.losses.research import spatial_photometric_loss

    scene = world.make_scene(np.random.default_rng(5), 4.0, seed=5)
    xy, yaw = scene.ego_pose(1.0)
    T_ge = pose_matrix_np([xy[0], xy[1], 0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    cams = [_yawed_camera(y, l) for y, l in ((25, 0.4), (0, 0.0), (-25, -0.4))]  # overlapping fields of view
    imgs, depths = zip(*(_render(scene, T_ge, T) for T in cams))
    depth = torch.stack(depths)[None, :, None]
    ok = depth > 0

    def loss(scale):
        out = {"target": torch.stack(imgs)[None], "T_ref_cam": torch.tensor(np.stack(cams), dtype=torch.float32)[None],
               "K_render": torch.tensor(K, dtype=torch.float32).expand(1, 3, 3, 3),
               "expected_depth": torch.where(ok, depth * scale, torch.full_like(depth, 1e3)), "alpha": ok.float()}
        c = make_config("cpu-tiny")
        return float(spatial_photometric_loss(out, c.near, c.far, c.ssim_weight, c.pc_alpha_threshold))

    losses = {s: loss(s) for s in (0.7, 0.85, 1.0, 1.2, 1.5)}
    assert losses[1.0] < 0.05 and losses[1.0] < 0.6 * min(losses[0.85], losses[1.2])  # measured 0.038 vs 0.072
    assert losses[0.7] > losses[0.85] > losses[1.0] and losses[1.5] > losses[1.2] > losses[1.0]


def test_view_neighbours_of_the_nuscenes_rig_are_the_ring():
    from visionpad.conventions import CAMERA_CHANNELS
    from visionpad.geometry.camera import nearest_view_neighbours
    from visionpad.synth import rig

    T = []
    for ch in CAMERA_CHANNELS:
        t, q = rig.CAMERAS[ch][3], rig.CAMERAS[ch][4]
        T.append(pose_matrix_np(t, q))
    nb = nearest_view_neighbours(torch.tensor(np.stack(T)))
    got = {CAMERA_CHANNELS[i]: {CAMERA_CHANNELS[j] for j in nb[i].tolist()} for i in range(6)}
    ring = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"]
    for i, ch in enumerate(ring):
        assert got[ch] == {ring[i - 1], ring[(i + 1) % 6]}, ch


def test_motion_along_the_ego_path_is_explained_by_a_scaled_static_depth():
    """Why no monocular temporal loss sees traffic moving parallel to the ego (synth.world): a point
    moving with velocity u along the camera's translation t projects, in the next frame, exactly
    where the static reprojection of depth s * d puts it, s = |t| / (|t| - |u|). Motion across the
    translation has no such depth. Checked on ``reproject`` with a coordinate-ramp source image
    (bilinear sampling of a linear ramp returns the sampling position exactly)."""
    from visionpad.losses.photometric import reproject

    H, W = 30, 40
    K = torch.tensor([[30.0, 0, 19.5], [0, 30.0, 14.5], [0, 0, 1]])
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    ramp = torch.stack([xs / W, ys / H, torch.zeros_like(xs)])[None]            # [1,3,H,W]
    d = torch.full((1, 1, H, W), 8.0)                                            # a fronto-parallel plane at 8 m
    t = torch.tensor([0.6, 0.0, 0.0])                                            # camera moves sideways 0.6 m
    T_src_tgt = torch.eye(4)[None]
    T_src_tgt[0, :3, 3] = -t                                                     # static points shift by -t

    def true_uv(u):  # where the moving points are seen from the next camera, in pixels
        P = torch.stack([(xs - K[0, 2]) / K[0, 0] * d[0, 0], (ys - K[1, 2]) / K[1, 1] * d[0, 0], d[0, 0]], -1)
        Q = P + u - t
        return torch.stack([K[0, 0] * Q[..., 0] / Q[..., 2] + K[0, 2], K[1, 1] * Q[..., 1] / Q[..., 2] + K[1, 2]], -1)

    def static_uv(scale):
        warped, inside = reproject(ramp, d * scale, K[None], K[None], T_src_tgt)
        return torch.stack([warped[0, 0] * W, warped[0, 1] * H], -1), inside[0, 0]

    along = torch.tensor([0.4, 0.0, 0.0])                                        # same direction, slower than the ego
    s = float(t.norm() / (t.norm() - along.norm()))
    uv, inside = static_uv(s)
    ref = true_uv(along)
    ok = inside & (ref[..., 0] > 1) & (ref[..., 0] < W - 2)
    assert ok.sum() > 100
    assert torch.allclose(uv[ok], ref[ok], atol=1e-3)
    # the wrong depth is s = 3x the true one, what the demo's co-moving objects show (2.6-3.4x)
    assert s == pytest.approx(3.0)
    across = torch.tensor([0.0, 0.4, 0.0])                                       # across t: no scale explains it
    ref = true_uv(across)
    motion = float((static_uv(1.0)[0] - ref)[ok].norm(dim=-1).mean())            # what the motion adds, pixels
    best = min(float((static_uv(k)[0] - ref)[ok].norm(dim=-1).mean()) for k in np.linspace(0.3, 6.0, 115))
    assert motion > 1.0 and best > 0.9 * motion
