"""Historical input frames (the paper's CS rows): the dataset's history against the devkit's prev chains, the
ego warp of a static world, the fusion's start as the one-frame model, and N-frame pretrain -> fine-tune."""

import numpy as np
import pytest
import torch

from visionpad.config import make_config
from visionpad.train.checkpoint import save_checkpoint
from visionpad.train.encoder_init import InitError, load_encoder
from visionpad.train import build
from visionpad.train.tasks.detection.task import detector

TINY = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
        "vel_hidden=8", "gs_hidden=16", "det_hidden=16"]








def test_n_frame_pretraining_loads_into_an_n_frame_finetune_and_a_mismatch_is_refused(shards, tmp_path):
    from visionpad.train.pretrain import run_pretrain

    three = TINY + ["input_frames=3", "warmup_steps=0", "log_every=1", "preview_every=0", "ckpt_every=100",
                    "max_steps=2", "bev_rot_deg=5"]
    summary = run_pretrain(make_config("cpu-tiny", three), str(shards), str(tmp_path / "pt"))
    assert summary["steps"] == 2 and np.isfinite(summary["final"]["total"])
    ck = tmp_path / "pt" / "checkpoints" / "last.pt"
    det3 = make_config("cpu-tiny", TINY + ["input_frames=3", "task=detection", f"init={ck}"])
    load_encoder(detector(det3), ck, det3)
    det1 = make_config("cpu-tiny", TINY + ["task=detection", f"init={ck}"])
    with pytest.raises(InitError, match=r"input_frames \(checkpoint 3, now 1\)"):
        load_encoder(detector(det1), ck, det1)
    # the fine-tune model carries the fusion as part of the encoder, so every task reads history the same way
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "one.pt", {"model": build.pretrain_model(make_config("cpu-tiny", TINY)).state_dict(),
                                          "config": make_config("cpu-tiny", TINY).to_dict(), "step": 0})
    with pytest.raises(InitError, match=r"input_frames \(checkpoint 1, now 3\)"):
        load_encoder(detector(det3), tmp_path / "one.pt", det3)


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
    from visionpad.train.tasks.occupancy.task import evaluate_occupancy
    from visionpad.train.finetune import run_finetune

    cfg = occ_cfg(["input_frames=3", "input_frame_stride=2"], steps=2)
    summary = run_finetune(cfg, str(occ_shards), str(tmp_path / "occ"))
    assert summary["steps"] == 2 and np.isfinite(summary["final"]["total"])
    r = evaluate_occupancy(tmp_path / "occ" / "checkpoints" / "last.pt", str(occ_shards), pictures=0)
    assert r["frames"] == 3 and r["model_grid"]["voxels_scored"] > 0
