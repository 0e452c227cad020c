"""Map fine-tuning: the head reads the volume at the canvas cells, the loss goes down, exact resume, --init,
evaluation with both protocols and pictures."""

import json

import pytest
import torch
import torch.nn.functional as F

from visionpad.config import ConfigError, make_config
from visionpad.map.canvas import parse_canvas
from visionpad.map.classes import BEVFUSION_CLASSES, MAP_CLASSES
from visionpad.map.head import OUTSIDE_LOGIT
from visionpad.train.finetune import run_finetune
from visionpad.train.tasks.map.task import map_model

from tests.train.test_finetune import (TINY, _pretrain_checkpoint, cfg_maker, check_exact_resume,
                                      check_init_loads_the_encoder, check_loss_falls)

map_cfg = cfg_maker("map", "map_hidden=8")


def test_head_reads_the_grid_at_the_canvas_cells_and_nothing_outside():
    cfg = map_cfg()
    m = map_model(cfg).eval()
    head = m.map_head
    canvas = parse_canvas(cfg.map_canvas)
    X, Y, Z = cfg.grid_dims
    # a BEV feature equal to each grid cell's centre x is read back at each canvas cell's centre x
    xs = cfg.grid_min[0] + (torch.arange(X) + 0.5) * (cfg.grid_max[0] - cfg.grid_min[0]) / X
    ys = cfg.grid_min[1] + (torch.arange(Y) + 0.5) * (cfg.grid_max[1] - cfg.grid_min[1]) / Y
    for axis, vals in ((0, xs), (1, ys)):
        f = (vals.reshape(1, 1, X, 1) if axis == 0 else vals.reshape(1, 1, 1, Y)).expand(1, 1, X, Y).contiguous()
        got = F.grid_sample(f, head.sample_grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0, 0]
        i0, i1, j0, j1 = head.crop
        want = torch.from_numpy(canvas.centres()[i0:i1, j0:j1, axis]).float()
        inner = (slice(2, -2), slice(2, -2))   # the outer half cell is blended with the zero padding
        assert torch.allclose(got[inner], want[inner], atol=1e-4)
    logits = head(torch.randn(1, cfg.voxel_channels, X, Y, Z))
    assert logits.shape == (1, len(MAP_CLASSES), *canvas.dims)
    inside = torch.from_numpy(canvas.inside(cfg.grid_min, cfg.grid_max))
    assert (logits[0][:, ~inside] == OUTSIDE_LOGIT).all() and (logits[0][:, inside] != OUTSIDE_LOGIT).all()
    with pytest.raises(ConfigError, match="map_canvas"):
        map_cfg(["map_canvas=huge"])


def test_init_loads_the_encoder_into_the_map_model(tmp_path):
    check_init_loads_the_encoder(map_model, map_cfg, tmp_path)


@pytest.mark.slow
def test_map_finetune_lowers_the_loss_and_resumes_exactly(det_shards, tmp_path):
    _pretrain_checkpoint(tmp_path / "pt.pt")
    check_loss_falls(map_cfg(steps=16, init=str(tmp_path / "pt.pt")), det_shards, tmp_path / "long", 0.8, ("focal",))
    check_exact_resume(map_cfg, det_shards, tmp_path)


def test_evaluate_map_end_to_end_and_cli(det_shards, tmp_path, capsys):
    from visionpad.cli.main import main
    from visionpad.train.tasks.map.task import evaluate_map, format_map

    run = tmp_path / "ft"
    run_finetune(map_cfg(steps=2), str(det_shards), str(run))
    res = evaluate_map(run / "checkpoints" / "last.pt", str(det_shards), pictures=1)
    assert res["split"] == "val" and res["frames"] == 3 and res["canvas"]["dims"] == [200, 200]
    for view in ("whole_canvas", "model_grid"):
        b, u = res[view]["bevfusion"], res[view]["uniad"]
        assert set(b["iou_per_class"]) == set(BEVFUSION_CLASSES) and "carpark_area" in b["absent_classes"]
        assert all(v is None or 0 <= v <= 1 for v in b["iou_per_class"].values())
        assert u["iou"]["lanes"] is not None and 0 <= u["iou"]["lanes"] <= 1
    # outside the grid nothing is predicted: the whole canvas has the grid's true positives and more misses
    assert res["whole_canvas"]["uniad"]["intersection"]["drivable"] == res["model_grid"]["uniad"]["intersection"]["drivable"]
    assert res["whole_canvas"]["uniad"]["union"]["drivable"] > res["model_grid"]["uniad"]["union"]["drivable"]
    pics = sorted(p.name for p in (run / "eval_map_val" / "pictures").glob("*.png"))
    assert len(pics) == 2 and any(p.endswith("_bev.png") for p in pics) and any("CAM_FRONT" in p for p in pics)
    assert "BEVFusion mIoU" in format_map(res) and "lanes IoU" in format_map(res)
    rc = main(["evaluate", "--task", "map", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--shards",
               str(det_shards), "--json", str(tmp_path / "m.json"), "--pictures", "0"])
    assert rc == 0 and json.loads((tmp_path / "m.json").read_text())["frames"] == 3
    assert "UniAD lanes IoU" in capsys.readouterr().out
    # a detection checkpoint is not a map model
    det = tmp_path / "det"
    run_finetune(make_config("cpu-tiny", TINY + ["task=detection", "init=scratch", "max_steps=1"]), str(det_shards),
                 str(det))
    rc = main(["evaluate", "--task", "map", "--checkpoint", str(det / "checkpoints" / "last.pt"), "--shards",
               str(det_shards)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "not a map fine-tune" in err[-1]
