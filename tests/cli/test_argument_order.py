"""Flags and key=value overrides are read wherever they stand (requeue scripts write them in every order)."""

import pytest

from visionpad.cli.main import parse
from visionpad.cli.training import resume_mode


@pytest.mark.parametrize("argv", [
    ["pretrain", "--shards", "S", "--resume", "auto", "--out", "R", "max_steps=2"],
    ["pretrain", "--shards", "S", "--out", "R", "max_steps=2", "--resume", "auto"],
    ["pretrain", "max_steps=2", "--resume", "auto", "--shards", "S", "--out", "R"],
    ["-v", "pretrain", "--out", "R", "max_steps=2", "--shards", "S", "--resume", "auto"]])
def test_resume_auto_and_overrides_in_any_order(argv):
    _, args = parse(argv)
    # --shards repeats (streams): a list
    assert resume_mode(args) == "auto" and args.overrides == ["max_steps=2"] and (args.shards, args.out) == (["S"], "R")


def test_finetune_and_evaluate_read_their_options_after_overrides():
    _, args = parse(["finetune", "lr=1e-3", "--task", "map", "--shards", "S", "subset=0.5", "--init", "scratch",
                     "--out", "R"])
    assert args.task == "map" and args.overrides == ["lr=1e-3", "subset=0.5"] and args.init == "scratch"
    _, args = parse(["evaluate", "--shards", "S", "--checkpoint", "C", "--task", "detection", "--pictures", "0"])
    assert (args.task, args.pictures, args.checkpoint) == ("detection", 0, "C")


def test_an_option_given_twice_is_an_error_not_dropped(capsys):
    import pytest

    from visionpad.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["prep", "--dataroot", "A", "--out", "x", "--out", "y"])   # --dataroot is repeatable: --out is not
    assert e.value.code == 2 and "--out given 2 times" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["pretrain", "--shards", "s", "--out", "o", "--max-steps=2", "--max-steps", "3"])
    assert "--max-steps given 2 times" in capsys.readouterr().err
