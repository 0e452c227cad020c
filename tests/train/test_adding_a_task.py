"""The recipe of docs/adding-a-task.md, followed literally: its code blocks written into the two folders of a task
(a scratch folder on the package's search path for each), and nothing else; the new task then trains, validates and
evaluates through the CLI, and the CLI lists it."""

import json
import re
import sys
from pathlib import Path

import pytest
import torch

import visionpad
import visionpad.train.tasks as registry
from visionpad.cli.main import main

from .test_finetune import TINY

DOC = Path(__file__).resolve().parents[2] / "docs" / "adding-a-task.md"
BLOCK = re.compile(r"^`([\w/.]+\.py)`[^\n]*:\n\n```python\n(.*?)^```", re.S | re.M)


def doc_files() -> dict[str, str]:
    """{path: source} of every code block of the doc headed by its file's path."""
    return {path: src for path, src in BLOCK.findall(DOC.read_text())}


@pytest.fixture
def crowd(tmp_path, monkeypatch):
    files = doc_files()
    roots = {"visionpad/": tmp_path / "pure", "train/tasks/": tmp_path / "training"}
    for path, src in files.items():
        prefix = next(p for p in roots if path.startswith(p))
        target = roots[prefix] / path[len(prefix):]
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(src)
    monkeypatch.setattr(visionpad, "__path__", [*visionpad.__path__, str(roots["visionpad/"])])
    monkeypatch.setattr(registry, "__path__", [*registry.__path__, str(roots["train/tasks/"])])
    yield files
    for name in [m for m in sys.modules if m.startswith(("visionpad.crowd", "visionpad.train.tasks.crowd"))]:
        del sys.modules[name]


def test_the_doc_names_both_folders_and_nothing_else():
    paths = list(doc_files())
    assert {p.split("/crowd/")[0] for p in paths} == {"visionpad", "train/tasks"}
    assert "train/tasks/crowd/__init__.py" in paths and "visionpad/crowd/head.py" in paths


@pytest.mark.slow
def test_a_task_from_its_two_folders_trains_validates_and_evaluates_through_the_cli(crowd, det_shards, tmp_path,
                                                                                   capsys):
    assert "crowd" in registry.finetune_task_names()
    with pytest.raises(SystemExit):
        main(["finetune", "--help"])
    assert "crowd" in capsys.readouterr().out
    run = tmp_path / "run"
    head = [t for t in TINY if not t.startswith("det_")]
    rc = main(["finetune", "--task", "crowd", "--shards", str(det_shards), "--init", "scratch", "--out", str(run),
               *head, "max_steps=4", "schedule_steps=4", "eval_every=2"])
    assert rc == 0
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "val_mae" in r] == [2, 4]
    assert (run / "checkpoints" / "best.pt").exists()
    out = tmp_path / "eval.json"
    rc = main(["evaluate", "--task", "crowd", "--checkpoint", str(run / "checkpoints" / "last.pt"),
               "--shards", str(det_shards), "--json", str(out)])
    assert rc == 0 and "count MAE" in capsys.readouterr().out
    res = json.loads(out.read_text())
    # an independent loop over the val key frames: the counts of the devkit's own annotation table
    from nuscenes.nuscenes import NuScenes

    from visionpad.datasets import StreamingLoader
    from visionpad.shards.index import read_index
    from visionpad.shards.splits import resolve_split
    from visionpad.train import build
    from visionpad.train.encoder_init import load_trained

    src = read_index(str(det_shards)).source
    nusc = NuScenes(src.version, src.local_dataroot(), verbose=False)
    val = resolve_split("val", src.local_dataroot(), src.version)
    counts = {s["token"]: len(s["anns"]) for s in nusc.sample if nusc.get("scene", s["scene_token"])["name"] in val}
    model, cfg = load_trained(run / "checkpoints" / "last.pt", "crowd")
    ds = build.dataset(cfg, str(det_shards), "evaluate", fields=(), split="val")
    errors = []
    with torch.no_grad():
        for batch in StreamingLoader(ds):
            pred = float(model(batch)["count"][0])
            errors.append(abs(pred - counts[batch["sample_token"][0]]))
    assert res["frames"] == len(counts) == len(errors)
    assert res["every_frame"]["mae"] == pytest.approx(sum(errors) / len(errors), rel=1e-6)
    # the data-efficiency report tables the task from its declarations alone
    from visionpad.train.data_efficiency import table

    runs = [{"fraction": 1.0, "init": init, "seed": s, "every_frame": {"mae": m}}
            for init, s, m in (("scratch", 0, 1.0), ("scratch", 1, 3.0), ("pretrained", 0, 2.0), ("pretrained", 1, 2.0))]
    lines = table({"options": {"task": "crowd"}, "runs": runs})
    assert lines[0].startswith("| labels | init | MAE |") and "| 1 | scratch | 2.0000 ± 1.0000 | 2 |" in lines
