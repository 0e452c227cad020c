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


def test_one_version_printed_by_version(capsys):
    import re
    from pathlib import Path

    import pytest

    import visionpad
    from visionpad.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"visionpad {visionpad.__version__}"
    root = Path(__file__).resolve().parents[2]
    assert 'dynamic = ["version"]' in (root / "pyproject.toml").read_text()  # pyproject reads it, never restates it
    assert re.search(rf"^version: {re.escape(visionpad.__version__)}$", (root / "CITATION.cff").read_text(), re.M)
    assert f"## {visionpad.__version__}" in (root / "CHANGELOG.md").read_text()
