"""What a new user meets: help with defaults, `config show`, argument errors before any output, readable
`shards info`, labelled previews, and a report that counts a resumed run's whole training time."""

import dataclasses
import json

import numpy as np
import pytest

from visionpad.cli.main import main


def test_config_show_lists_every_key_with_its_meaning(capsys):
    from visionpad.config import Config

    assert main(["config", "show", "--preset", "light", "lr=1e-4"]) == 0
    out = capsys.readouterr().out
    lines = {l.split(" = ")[0]: l for l in out.splitlines() if " = " in l}
    assert set(lines) == {f.name for f in dataclasses.fields(Config)}
    assert all("  # " in l for l in lines.values())  # every key says what it is
    assert lines["lr"].startswith("lr = 0.0001") and lines["grid_dims"].startswith("grid_dims = (128, 128, 5)")
    assert main(["config", "show", "learning_rate=1"]) == 2
    assert "did you mean lr" in capsys.readouterr().err


def test_help_shows_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["synth", "--help"])
    assert "(default: 320)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    assert "15-19 min" in capsys.readouterr().out.replace("\n", " ")


@pytest.mark.parametrize("argv, msg", [
    (["pretrain", "--subset", "0"], "subset"), (["pretrain", "--subset", "1.5"], "subset"),
    (["pretrain", "--max-steps", "0"], "expected an integer >= 1"),
    (["finetune", "--init", "scratch", "--labels", "0"], "labels"),
    (["pretrain", "learning_rate=1"], "did you mean lr")])
def test_argument_errors_leave_no_output_folder(argv, msg, shards, tmp_path, capsys):
    out = tmp_path / "run"
    try:
        rc = main([argv[0], "--shards", str(shards), "--out", str(out), *argv[1:]])
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    assert rc == 2 and msg in capsys.readouterr().err
    assert not out.exists()


def test_shards_info_is_aligned_and_names_the_split(shards, capsys):
    assert main(["shards", "info", str(shards)]) == 0
    lines = capsys.readouterr().out.splitlines()
    table = lines[:lines.index(next(l for l in lines if l.startswith("schema")))]
    assert len({len(l) for l in table}) == 1  # every row as wide as the header
    assert table[-1].startswith("total") and "split None" not in "\n".join(lines) and "all scenes" in lines[-2]
    assert main(["shards", "dump", str(shards), "--format", "csv"]) == 0
    csv_lines = capsys.readouterr().out.splitlines()
    assert csv_lines[0].startswith("token,scene,channel") or "token" in csv_lines[0].split(",")
    assert len(csv_lines) > 10


def test_preview_has_labelled_rows_and_scales(monkeypatch):
    import torch

    from visionpad.config import make_config
    from visionpad.train import previews

    V, H, W = 2, 9, 16
    out = {"target": torch.rand(1, V, 3, H, W), "color": torch.rand(1, V, 3, H, W),
           "expected_depth": torch.rand(1, V, 1, H, W) * 30, "alpha": torch.ones(1, V, 1, H, W),
           "pc_error": torch.rand(1, V, 1, H, W)}
    texts = []
    real = previews.cv2.putText
    monkeypatch.setattr(previews.cv2, "putText", lambda img, s, *a, **k: (texts.append(s), real(img, s, *a, **k)))
    img = previews.preview_grid({}, out, make_config(), ["CAM_FRONT", "CAM_BACK"], "title")
    rows = 4  # input, rendered RGB, depth, residual (no warp in this output)
    tile_h = H * previews.TILE_SCALE
    assert img.shape[0] == 2 * previews.HEADER_H + rows * tile_h + 2 * previews.BAR_H
    assert img.shape[1] == previews.LABEL_W + V * W * previews.TILE_SCALE
    for t in ("input view", "rendered RGB", "rendered depth", "photometric residual", "CAM_FRONT", "CAM_BACK",
              "0 m", "40 m", "title"):
        assert t in texts, t
    # the label column is drawn (not black) beside every row; the tiles hold the images
    assert img[2 * previews.HEADER_H:2 * previews.HEADER_H + tile_h, :previews.LABEL_W].max() > 0


def test_loss_curve_smoothing_starts_at_the_first_step():
    from visionpad.train.report import _smooth

    y = np.array([4.0, 2.0, 6.0, 8.0, 10.0])
    assert np.allclose(_smooth(y, 2), [4.0, 3.0, 4.0, 7.0, 9.0])
    assert len(_smooth(y, 30)) == len(y)


@pytest.mark.slow
def test_report_counts_the_whole_training_time_after_a_resume(tmp_path, monkeypatch):
    from visionpad.train.demo import DemoOptions, run_demo
    from visionpad.train.loop import run_training

    opt = DemoOptions(out=str(tmp_path / "demo"), scenes=3, seconds=2.0, width=64, height=36, steps=4, workers=1,
                      overrides=("input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,4)", "voxel_channels=8",
                                 "feat_channels=8", "vel_hidden=8", "gs_hidden=16", "preview_every=0", "warmup_steps=1",
                                 "ckpt_every=2"))
    import visionpad.train.pretrain as pt

    calls = []

    def stop_at_2(cfg, build, out, **kw):  # the first call stops after 2 steps, as a killed run would
        if not calls:
            calls.append(1)
            return run_training(dataclasses.replace(cfg, max_steps=2), build, out, **kw)
        return run_training(cfg, build, out, **kw)

    monkeypatch.setattr(pt, "run_training", stop_at_2)
    first = run_demo(opt)
    assert "resumed" not in (tmp_path / "demo" / "report.md").read_text().split("## Held-out")[0]
    second = run_demo(opt)
    report = (tmp_path / "demo" / "report.md").read_text()
    rows = [json.loads(l) for l in (tmp_path / "demo" / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert second["train_seconds"] == pytest.approx(rows[-1]["elapsed_s"], rel=0.5)
    assert second["train_seconds"] > first["train_seconds"] * 0.9 and rows[-1]["elapsed_s"] > rows[1]["elapsed_s"]
    assert "4 steps in" in report and "resumed at step 2" in report
    assert "Time per stage in this call: synth reused" in report
    assert (tmp_path / "demo" / "heldout_before_after.png").stat().st_size > 1000


@pytest.mark.parametrize("override, key", [
    ("tile_size=0", "tile_size"), ("batch_size=0", "batch_size"), ("feat_stride=-1", "feat_stride"),
    ("grid_max=(24,24,-2)", "grid_max"), ("grid_dims=(0,4,4)", "grid_dims"), ("mask_ratio=1", "mask_ratio"),
    ("near=0", "near"), ("far=0.05", "far"), ("warmup_steps=-1", "warmup_steps"), ("epochs=-2", "epochs"),
    ("offsets=(0,1)", "offsets"), ("lr=0", "lr"), ("render_size=(0,5)", "render_size"), ("anchor=frames", "anchor")])
def test_config_values_are_checked_once_with_the_key_named(override, key):
    from visionpad.config import PRESETS, ConfigError, make_config

    with pytest.raises(ConfigError, match=key):
        make_config("cpu-tiny", [override])
    for p in PRESETS:  # every preset itself is valid
        make_config(p)


def test_every_subcommand_reports_the_projects_errors_in_one_line(tmp_path, capsys):
    (tmp_path / "index.json").write_text("[1, 2]")
    (tmp_path / "foreign.pt").write_bytes(b"not a checkpoint")
    cases = [(["pretrain", "--shards", str(tmp_path), "--out", str(tmp_path / "r")], "not a shard index"),
             (["evaluate", "--checkpoint", str(tmp_path / "foreign.pt"), "--shards", str(tmp_path)], "foreign.pt"),
             (["render", "--checkpoint", str(tmp_path / "foreign.pt"), "--shards", str(tmp_path), "--out",
               str(tmp_path / "o")], "foreign.pt")]
    for argv, msg in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("error: ") and msg in err[-1] and "Traceback" not in "\n".join(err), argv


def test_a_full_disk_is_one_line():
    import errno

    from visionpad.cli.main import one_line_error

    e = OSError(errno.ENOSPC, "No space left on device", "/data/out/shard-00001.cams.arrow")
    assert one_line_error(e).startswith("no space left on device while writing /data/out/shard-00001.cams.arrow")
    assert one_line_error(KeyError("x")) is None  # a bug keeps its traceback
