"""The `visionpad` entry point: top-level help imports no torch; each subcommand builds its own parser."""

import subprocess
import sys

import pytest


def test_top_level_help_imports_no_torch():
    code = ("import sys\nfrom visionpad.cli.main import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip().endswith("NO-TORCH") and "finetune" in r.stdout and "data-efficiency" in r.stdout


@pytest.mark.parametrize("command,flag", [("finetune", "--init"), ("evaluate", "--task"), ("synth", "--all-classes"),
                                          ("data-efficiency", "--fractions")])
def test_subcommand_help_lists_its_arguments(command, flag, capsys):
    from visionpad.cli.main import main

    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0 and flag in capsys.readouterr().out


def test_no_command_prints_help_and_exits_2(capsys):
    from visionpad.cli.main import main

    assert main([]) == 2 and "COMMAND" in capsys.readouterr().out
