"""Historical input frames (the paper's CS rows): the dataset's history against the devkit's prev chains, the
ego warp of a static world, the fusion's start as the one-frame model, and N-frame pretrain -> fine-tune."""

import numpy as np
import pytest
import torch
from tests.devkit_helpers import T_devkit as T

from visionpad.config import make_config
from visionpad.datasets import AdjacentFrameDataset, collate
from visionpad.datasets.adjacent import DEFAULT_MAX_GAP_US
from visionpad.geometry.voxels import ego_warp_volume, voxel_centres
from visionpad.model import VisionPAD
from visionpad.model.detector import Detector
from visionpad.train.checkpoint import save_checkpoint
from visionpad.train.init import InitError, load_encoder

TINY = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
        "vel_hidden=8", "gs_hidden=16", "det_hidden=16"]


def test_history_follows_each_cameras_prev_chain_and_stands_in_at_a_scene_start(shards, nusc):
    plain = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), anchor="sweeps")
    ds = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(), anchor="sweeps", history=(2, 4))
    assert len(ds) == len(plain)  # history never drops a sample
    assert "history" not in next(iter(plain)) and "history" not in plain.identity()
    stand_ins = 0
    for s in ds:
        assert sorted(s["history"]) == [-4, -2]
        for h in (2, 4):
            f = s["history"][-h]
            for v, tok in enumerate(s["token"]):
                walk, steps = nusc.get("sample_data", tok), 0
                while steps < h and walk["prev"]:
                    prev = nusc.get("sample_data", walk["prev"])
                    if walk["timestamp"] - prev["timestamp"] > DEFAULT_MAX_GAP_US:  # dropped frames: a gap
                        break
                    walk, steps = prev, steps + 1
                assert f["token"][v] == walk["token"]          # the frame h sweeps back, else the oldest there is
                assert bool(f["valid"][v]) == (steps == h)
                stand_ins += steps < h
                cur = nusc.get("sample_data", tok)
                assert f["dt_s"][v].item() == pytest.approx((walk["timestamp"] - cur["timestamp"]) / 1e6, abs=1e-6)
                Te = np.linalg.inv(T(nusc.get("ego_pose", walk["ego_pose_token"]))) @ \
                    T(nusc.get("ego_pose", cur["ego_pose_token"]))
                np.testing.assert_allclose(f["T_egoadj_ego"][v].numpy(), Te, atol=2e-5)
    assert stand_ins > 0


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
    m1 = VisionPAD(one)
    torch.manual_seed(0)
    m3 = VisionPAD(three)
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


def test_n_frame_pretraining_loads_into_an_n_frame_finetune_and_a_mismatch_is_refused(shards, tmp_path):
    from visionpad.train.pretrain import run_pretrain

    three = TINY + ["input_frames=3", "warmup_steps=0", "log_every=1", "preview_every=0", "ckpt_every=100",
                    "max_steps=2", "bev_rot_deg=5"]
    summary = run_pretrain(make_config("cpu-tiny", three), str(shards), str(tmp_path / "pt"))
    assert summary["steps"] == 2 and np.isfinite(summary["final"]["total"])
    ck = tmp_path / "pt" / "checkpoints" / "last.pt"
    det3 = make_config("cpu-tiny", TINY + ["input_frames=3", "task=detection", f"init={ck}"])
    load_encoder(Detector(det3), ck, det3)
    det1 = make_config("cpu-tiny", TINY + ["task=detection", f"init={ck}"])
    with pytest.raises(InitError, match=r"input_frames \(checkpoint 3, now 1\)"):
        load_encoder(Detector(det1), ck, det1)
    # the fine-tune model carries the fusion as part of the encoder, so every task reads history the same way
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "one.pt", {"model": VisionPAD(make_config("cpu-tiny", TINY)).state_dict(),
                                          "config": make_config("cpu-tiny", TINY).to_dict(), "step": 0})
    with pytest.raises(InitError, match=r"input_frames \(checkpoint 1, now 3\)"):
        load_encoder(Detector(det3), tmp_path / "one.pt", det3)


def test_a_three_frame_detection_finetune_runs_from_the_three_frame_pretraining(det_shards, tmp_path):
    from visionpad.train.finetune import run_finetune
    from visionpad.train.pretrain import run_pretrain

    common = TINY + ["input_frames=3", "warmup_steps=0", "log_every=1", "preview_every=0", "ckpt_every=100"]
    run_pretrain(make_config("cpu-tiny", common + ["max_steps=1"]), str(det_shards), str(tmp_path / "pt"))
    ck = tmp_path / "pt" / "checkpoints" / "last.pt"
    cfg = make_config("cpu-tiny", common + ["task=detection", f"init={ck}", "max_steps=2"])
    summary = run_finetune(cfg, str(det_shards), str(tmp_path / "det"))
    assert summary["steps"] == 2 and np.isfinite(summary["final"]["total"])


def test_a_three_frame_occupancy_finetune_and_evaluation_run(occ_shards, tmp_path):
    from tests.occupancy.test_finetune_occupancy import occ_cfg
    from visionpad.train.evaluate_occupancy import evaluate_occupancy
    from visionpad.train.finetune import run_finetune

    cfg = occ_cfg(["input_frames=3", "input_frame_stride=2"], steps=2)
    summary = run_finetune(cfg, str(occ_shards), str(tmp_path / "occ"))
    assert summary["steps"] == 2 and np.isfinite(summary["final"]["total"])
    r = evaluate_occupancy(tmp_path / "occ" / "checkpoints" / "last.pt", str(occ_shards), pictures=0)
    assert r["frames"] == 3 and r["model_grid"]["voxels_scored"] > 0
