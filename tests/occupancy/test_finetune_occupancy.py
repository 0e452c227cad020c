"""Occupancy fine-tuning: the head reads the Occ3D grid, the loss goes down, exact resume, --init, evaluation."""

import json

import numpy as np
import pytest
import torch

from visionpad.occupancy.model import occ_points_in_ref
from visionpad.occupancy import classes as oc
from visionpad.train.finetune import run_finetune
from visionpad.train.tasks.occupancy.task import occupancy_model

from tests.train.test_finetune import (_pretrain_checkpoint, cfg_maker, check_exact_resume,
                                      check_init_loads_the_encoder, check_loss_falls)

occ_cfg = cfg_maker("occupancy", "occ_hidden=8")


def test_head_samples_the_volume_at_the_occ3d_voxel_centres():
    cfg = occ_cfg()
    m = occupancy_model(cfg).eval()
    head = m.occ_head
    T = torch.eye(4)[None]
    T[0, :3, 3] = torch.tensor([0.5, -0.3, 0.0])
    ctr = torch.from_numpy(oc.occ3d_voxel_centres().reshape(-1, 3).astype(np.float32))
    pts = occ_points_in_ref(T, ctr)
    assert torch.allclose(pts[0], ctr + T[0, :3, 3])
    inside = head.inside(pts[0])
    lo, hi = torch.tensor(cfg.grid_min), torch.tensor(cfg.grid_max)
    assert torch.equal(inside, ((pts[0] >= lo) & (pts[0] < hi)).all(-1)) and 0 < inside.float().mean() < 1
    # a feature volume that is linear in x is read back at each point's x (trilinear, metric grid)
    X, Y, Z = cfg.grid_dims
    xs = torch.linspace(cfg.grid_min[0], cfg.grid_max[0], X + 1)[:-1] + (cfg.grid_max[0] - cfg.grid_min[0]) / X / 2
    feats = xs.reshape(1, 1, X, 1, 1).expand(1, cfg.occ_hidden, X, Y, Z).contiguous()
    captured = {}
    head.classify.register_forward_hook(lambda mod, inp, out: captured.setdefault("x", inp[0]))
    p = torch.tensor([[[3.3, 1.0, 2.0], [-10.25, 5.0, 0.0]]])
    head.classify_points(feats, p)
    assert torch.allclose(captured["x"][0, :, 0], p[0, :, 0], atol=1e-5)


def test_init_loads_the_encoder_into_the_occupancy_model(tmp_path):
    check_init_loads_the_encoder(occupancy_model, occ_cfg, tmp_path)


@pytest.mark.slow
def test_occupancy_finetune_lowers_the_loss_and_resumes_exactly(occ_shards, tmp_path):
    _pretrain_checkpoint(tmp_path / "pt.pt")
    check_loss_falls(occ_cfg(["w_occ_lovasz=0.5"], steps=16, init=str(tmp_path / "pt.pt")), occ_shards,
                     tmp_path / "long", 0.95, ("ce", "lovasz"))   # measured: 3.35 -> 3.03
    check_exact_resume(occ_cfg, occ_shards, tmp_path)


def test_evaluate_occupancy_end_to_end_and_cli(occ_shards, det_shards, tmp_path, capsys):
    from visionpad.cli.main import main
    from visionpad.train.tasks.occupancy.task import evaluate_occupancy, format_occupancy

    run = tmp_path / "ft"
    run_finetune(occ_cfg(steps=2), str(occ_shards), str(run))
    res = evaluate_occupancy(run / "checkpoints" / "last.pt", str(occ_shards), pictures=1)
    assert res["split"] == "val" and res["frames"] == 3
    for key in ("occ3d", "model_grid"):
        m = res[key]
        assert m["miou"] is None or 0 <= m["miou"] <= 1
        assert 0 <= m["geometry_iou"] <= 1 and m["voxels_scored"] > 0
        assert "vegetation" in m["absent_classes"]  # the synthetic world has none
    assert res["model_grid"]["voxels_scored"] < res["occ3d"]["voxels_scored"]
    assert len(list((run / "eval_occupancy_val" / "pictures").glob("*.png"))) == 2
    assert "mIoU" in format_occupancy(res)
    assert json.loads((run / "eval_occupancy_val" / "metrics.json").read_text())["frames"] == 3
    rc = main(["evaluate", "--task", "occupancy", "--checkpoint", str(run / "checkpoints" / "last.pt"),
               "--shards", str(det_shards)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("error: ") and "--occ-root" in err[-1]
