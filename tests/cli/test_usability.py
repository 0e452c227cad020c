"""What a new user meets: help with defaults, `config show`, argument errors before any output, readable
`shards info`, labelled previews, and a report that counts a resumed run's whole training time."""

import dataclasses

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
    assert "it took 7 min with the compiled CPU rasterizer" in capsys.readouterr().out.replace("\n", " ")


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
    schema = next(l for l in lines if l.startswith("schema"))
    table = lines[:lines.index(schema)]
    assert len({len(l) for l in table}) == 1  # every row as wide as the header
    assert table[-1].startswith("total") and "split None" not in "\n".join(lines) and "all scenes" in schema
    assert any(l.startswith("map: ") for l in lines[lines.index(schema):])
    assert main(["shards", "dump", str(shards), "--format", "csv"]) == 0
    csv_lines = capsys.readouterr().out.splitlines()
    assert csv_lines[0].startswith("token,scene,channel") or "token" in csv_lines[0].split(",")
    assert len(csv_lines) > 10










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


def test_a_flag_and_an_override_of_one_key_must_agree_and_threads_are_saved(shards, tmp_path, capsys):
    import json

    out = tmp_path / "clash"
    rc = main(["pretrain", "--shards", str(shards), "--out", str(out), "--subset", "0.5", "subset=0.25"])
    assert rc == 2 and "--subset 0.5 vs subset=0.25" in capsys.readouterr().err and not out.exists()
    rc = main(["finetune", "--shards", str(shards), "--out", str(out), "--init", "scratch", "--labels", "0.5",
               "subset=0.25"])
    assert rc == 2 and "--labels 0.5 vs subset=0.25" in capsys.readouterr().err and not out.exists()
    ok = tmp_path / "ok"  # agreeing values are fine; --threads is part of the saved run configuration
    rc = main(["pretrain", "--shards", str(shards), "--out", str(ok), "--subset", "0.5", "--threads", "1",
               "--max-steps", "1", "subset=0.5", "input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,4)",
               "voxel_channels=8", "feat_channels=8", "vel_hidden=8", "gs_hidden=16", "preview_every=0"])
    assert rc == 0
    saved = json.loads((ok / "config.json").read_text())
    assert saved["threads"] == 1 and saved["subset"] == 0.5 and saved["max_steps"] == 1


def test_no_help_text_shows_an_argparse_dictionary(capsys):
    from visionpad.cli.main import COMMANDS

    for argv in [["--help"]] + [[c, "--help"] for c in COMMANDS]:
        with pytest.raises(SystemExit):
            main(argv)
        out = capsys.readouterr().out
        assert "{'option_strings'" not in out, argv
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "10/25/50/100 % of the labels" in capsys.readouterr().out


def test_the_earlier_dump_flag_works_with_a_notice(shards, capsys):
    assert main(["shards", "dump", str(shards), "--jsonl"]) == 0
    out = capsys.readouterr()
    assert "--jsonl is deprecated; use --format jsonl" in out.err
    import json

    assert json.loads(out.out.splitlines()[0])["channel"] == "CAM_FRONT"


def test_a_run_says_how_many_steps_run_and_warns_when_max_steps_exceeds_the_schedule(shards, tmp_path, caplog):
    import logging

    from tests.train.test_pretrain import TINY
    from visionpad.config import make_config
    from visionpad.train.pretrain import run_pretrain

    with caplog.at_level(logging.INFO):
        s = run_pretrain(make_config("cpu-tiny", [*TINY, "schedule_steps=0", "epochs=1", "max_steps=500"]), str(shards),
                         str(tmp_path / "r"))
    msgs = [r.getMessage() for r in caplog.records]
    per_epoch = s["steps"]
    assert per_epoch < 500
    assert any(m.startswith(f"{per_epoch} training steps: epochs=1 x {per_epoch} steps per epoch") for m in msgs), msgs
    warn = [m for m in msgs if "max_steps=500 is more than the schedule's" in m]
    assert warn and "epochs=" in warn[0] and "schedule_steps=" in warn[0]
    subset = next(m for m in msgs if m.startswith("subset: "))
    import re

    n, total = map(int, re.match(r"subset: (\d+) of (\d+) scenes \(fraction 1, seed 0\)", subset).groups())
    assert n == total > 1


def test_the_gpu_check_says_in_one_line_that_it_needs_a_gpu():
    import subprocess
    import sys

    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is here: make gpu-check runs the check itself")
    r = subprocess.run([sys.executable, "-m", "benchmarks.gpu_check"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "no CUDA device" in r.stderr


def test_resume_alone_takes_overrides_after_it_and_resume_auto_is_a_mode():
    import argparse

    from visionpad.cli.training import add_run_arguments, resume_mode

    p = argparse.ArgumentParser()
    add_run_arguments(p)
    base = ["--shards", "S", "--out", "O"]
    args = p.parse_args(base + ["--resume", "lr=1e-3"])
    assert resume_mode(args) is True and args.overrides == ["lr=1e-3"]
    args = p.parse_args(base + ["--resume", "auto", "lr=1e-3"])
    assert resume_mode(args) == "auto" and args.overrides == ["lr=1e-3"]
    assert resume_mode(p.parse_args(base)) is False
    from visionpad.config import ConfigError

    with pytest.raises(ConfigError, match="did you mean --resume auto"):
        resume_mode(p.parse_args(base + ["auto"]))
