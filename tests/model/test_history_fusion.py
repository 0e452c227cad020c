"""The history fusion of the encoder (the paper's CS rows): the ego warp of a static world and the N-frame model's
start as the one-frame model."""

import torch

from tests.train.test_history import TINY
from visionpad.config import make_config
from visionpad.datasets import AdjacentFrameDataset, collate
from visionpad.geometry.voxels import ego_warp_volume, voxel_centres
from visionpad.train import build


def test_a_static_world_seen_from_a_moved_ego_lands_in_place_after_the_warp(shards):
    """A feature field that is a linear function of the global position, laid on the historical frame's grid, is
    read back on the current grid at the same global positions (trilinear sampling is exact for a linear field
    away from the grid's border)."""
    ds = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), history=(6,))
    s = next(x for x in ds if bool(x["history"][-6]["valid"].all()))
    Tg_cur, Tg_h = s["T_global_ego"][0], s["history"][-6]["T_global_ego"][0]
    moved = float(torch.linalg.norm(Tg_cur[:3, 3] - Tg_h[:3, 3]))
    assert moved > 1.0  # the ego drove between the two frames
    lo, hi, dims = (-12.0, -12.0, -1.0), (12.0, 12.0, 5.0), (48, 48, 6)
    a = torch.tensor([[0.3, -0.2, 0.5], [0.05, 0.1, -0.4]], dtype=torch.float64)   # two channels
    origin = Tg_cur[:3, 3]

    def field(T_global_frame):  # [C, X, Y, Z] at the frame's voxel centres
        c = voxel_centres(lo, hi, dims, dtype=torch.float64)
        g = c @ T_global_frame[:3, :3].T + T_global_frame[:3, 3] - origin
        return torch.einsum("cj,xyzj->cxyz", a, g) + 1.0

    T_h_cur = torch.linalg.inv(Tg_h) @ Tg_cur
    warped = ego_warp_volume(field(Tg_h)[None].float(), T_h_cur[None].float(), lo, hi)[0].double()
    want = field(Tg_cur)
    q = voxel_centres(lo, hi, dims, dtype=torch.float64)
    p = q @ T_h_cur[:3, :3].T + T_h_cur[:3, 3]                       # where each current centre is in the old frame
    half = torch.tensor([(h_ - l_) / n / 2 for l_, h_, n in zip(lo, hi, dims)], dtype=torch.float64)
    inner = ((p > torch.tensor(lo) + half) & (p < torch.tensor(hi) - half)).all(-1)
    assert inner.float().mean() > 0.5
    err = (warped - want).abs()[:, inner]
    assert float(err.max()) < 1e-3 * float(want.abs().max())
    outside = ((p < torch.tensor(lo)) | (p > torch.tensor(hi))).any(-1)
    assert outside.any() and float(warped[:, outside].abs().max()) == 0.0  # unseen by the old frame: zeros


def test_an_n_frame_model_starts_as_the_one_frame_model_and_learns_from_history(shards):
    one = make_config("cpu-tiny", TINY)
    three = make_config("cpu-tiny", TINY + ["input_frames=3", "input_frame_stride=2"])
    assert three.history_offsets() == (2, 4) and one.history_offsets() == ()
    torch.manual_seed(0)
    m1 = build.pretrain_model(one)
    torch.manual_seed(0)
    m3 = build.pretrain_model(three)
    assert not any(k.startswith("history_fusion") for k in m1.state_dict())
    m3.load_state_dict({**m3.state_dict(), **m1.state_dict()})
    ds = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(1,), history=three.history_offsets())
    b = collate([next(iter(ds))])
    m1.eval(), m3.eval()
    v1, _ = m1.encode_batch(b)
    v3, _ = m3.encode_batch(b)
    torch.testing.assert_close(v3, v1, rtol=1e-5, atol=1e-6)   # identity on the current frame's channels at init
    m3.train()
    o = m3(b)
    o["color"].mean().backward()
    w = m3.history_fusion.mix.weight.grad                         # the mixing weights of the historical volumes
    C = three.voxel_channels
    assert float(w[:, C + 1:2 * (C + 1)].abs().sum()) > 0 and float(w[:, 2 * (C + 1):].abs().sum()) > 0
