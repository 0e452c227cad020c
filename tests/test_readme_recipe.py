"""The README's "On your own data" commands run as written, in order, on a tiny v1.0-trainval world: only the
paths and prep's worker count are this test's, and each command gains the small sizes and step counts that make it
a test."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from visionpad.cli.main import main as cli

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow

# what each command gains: the light preset at a test's size (the encoder keys reach finetune through the checkpoint)
SMALL = ["input_size=(64,36)", "render_size=(48,27)", "grid_dims=(16,16,4)", "voxel_channels=8", "feat_channels=8",
         "vel_hidden=8", "gs_hidden=16", "backbone_depths=(1,1,1,1)", "backbone_dims=(8,16,32,64)", "warmup_steps=1",
         "log_every=1", "preview_every=0", "eval_every=0"]
EXTRA = {"pretrain": ["--max-steps", "2", *SMALL], "finetune": ["--max-steps", "2",
         "det_hidden=16"], "data-efficiency": ["--fractions", "1", "--seeds", "0", "--epochs", "1", "--threads", "1",
         "det_hidden=16", "warmup_steps=1"]}


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## On your own data", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [line.split(" #", 1)[0].strip() for line in block.splitlines() if line.startswith("visionpad ")]


def test_the_readme_recipe_runs_in_order(det_root, tmp_path):
    lines = readme_commands()
    assert [shlex.split(c)[1] for c in lines] == ["prep", "shards", "pretrain", "finetune", "evaluate",
                                                  "data-efficiency"]
    for line in lines:
        line = line.replace("/data/nuscenes", str(det_root)).replace("--workers 8", "--workers 1")
        words = shlex.split(line.replace("shards/", f"{tmp_path}/shards/").replace("runs/", f"{tmp_path}/runs/"))[1:]
        rc = cli(words + EXTRA.get(words[0], []))
        assert rc == 0, line
    report = (tmp_path / "runs" / "de" / "report.md").read_text()
    assert "Named arms: pt = " in report and "| 1 | pt |" in report
