"""The defaults are the measured recipe: ``pretrain`` runs the ``measured`` recipe unless told otherwise (a run of
the earlier default resumes under it), ``finetune --init`` takes the checkpoint's preset and encoder, and a backbone
that starts from random weights at a fraction of the learning rate is named in one line."""

import dataclasses
import json
import logging

from visionpad.cli.main import main as cli
from visionpad.cli.pretrain import resumed_recipe
from visionpad.config import LOSS_PRESETS, make_config
from visionpad.train.optim import backbone_lr_notice

TINY = ["input_size=(64,36)", "render_size=(48,27)", "grid_dims=(16,16,4)", "voxel_channels=8", "feat_channels=8",
        "vel_hidden=8", "gs_hidden=16", "warmup_steps=1", "log_every=1", "preview_every=0"]


def test_pretrain_defaults_to_the_measured_recipe_and_finetune_takes_the_checkpoints_encoder(shards, tmp_path):
    pt = tmp_path / "pt"
    assert cli(["pretrain", "--shards", str(shards), "--out", str(pt), "--max-steps", "1", *TINY]) == 0
    cfg = json.loads((pt / "config.json").read_text())
    assert cfg["mask_ratio"] == 0 and {k: cfg[k] for k in LOSS_PRESETS["released-code"]} == LOSS_PRESETS["released-code"]
    paper = tmp_path / "paper"
    assert cli(["pretrain", "--shards", str(shards), "--out", str(paper), "--max-steps", "1", "--recipe", "paper",
                *TINY]) == 0
    cfg = json.loads((paper / "config.json").read_text())
    assert cfg["mask_ratio"] == 0.3 and cfg["w_img"] == LOSS_PRESETS["paper"]["w_img"]
    # no --preset, no encoder keys: the checkpoint's grid and sizes (cpu-tiny would have another grid)
    ft = tmp_path / "ft"
    assert cli(["finetune", "--shards", str(shards), "--init", str(pt / "checkpoints" / "last.pt"), "--out", str(ft),
                "--max-steps", "1", "det_hidden=8"]) == 0
    cfg = json.loads((ft / "config.json").read_text())
    assert cfg["grid_dims"] == [16, 16, 4] and cfg["voxel_channels"] == 8 and cfg["det_hidden"] == 8
    # an explicit --preset is the user's: the encoder then differs, and the message says which flag to drop
    assert cli(["finetune", "--shards", str(shards), "--init", str(pt / "checkpoints" / "last.pt"), "--out",
                str(tmp_path / "ft2"), "--max-steps", "1", "--preset", "cpu-tiny"]) == 2


def test_a_run_of_the_earlier_default_resumes_under_it(tmp_path, caplog):
    run = tmp_path / "run"
    run.mkdir()
    old = dataclasses.asdict(make_config("cpu-tiny"))  # the paper's weights and masking: the earlier default
    (run / "config.json").write_text(json.dumps(old))
    with caplog.at_level(logging.WARNING):
        assert resumed_recipe(str(run), True) == "paper"
    assert "earlier default recipe" in caplog.text
    assert resumed_recipe(str(run), False) == "measured"
    (run / "config.json").write_text(json.dumps({**old, "mask_ratio": 0.0}))
    assert resumed_recipe(str(run), True) == "measured"


def test_a_random_backbone_at_a_tenth_of_the_rate_is_named():
    light = make_config("light")
    assert "backbone_lr_mult=0.1" in backbone_lr_notice(light) and "backbone_init" in backbone_lr_notice(light)
    assert backbone_lr_notice(make_config("cpu-tiny")) is None  # its multiplier is 1
    assert backbone_lr_notice(dataclasses.replace(light, backbone_init="in1k.pth", init="scratch")) is None
    assert backbone_lr_notice(dataclasses.replace(light, task="detection", init="runs/pt/last.pt")) is None
