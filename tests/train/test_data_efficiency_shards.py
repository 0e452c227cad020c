"""The data-efficiency experiment on shards it did not make (an eight-camera ring prepared by hand, its own
pre-training checkpoint): report, figure and paired statistics for detection and map; the same command twice gives
the same numbers; a changed fine-tune config or re-prepared shards re-run exactly what depends on them; a plan of
one command line per run plus --gather, and Ray tasks with a worker killed mid-run, give the local report."""

from __future__ import annotations

import json
import os
import shlex
import signal
import threading
import time

import pytest

from visionpad.cli.main import main as cli
from visionpad.synth import SynthOptions, generate

pytestmark = pytest.mark.slow

WORLD = dict(version="v1.0-mini", rig="ring8", scenes=4, seconds=1.5, width=64, height=36, seed=5, supersample=1,
             drop_prob=0.0, occ3d=False, all_classes=True, occ_min=(-8.0, -8.0, -2.0), occ_max=(8.0, 8.0, 4.0),
             occ_voxel=2.0)
MODEL = ["input_size=(64,36)", "render_size=(48,27)", "grid_dims=(24,24,4)", "voxel_channels=8", "feat_channels=8",
         "vel_hidden=8", "gs_hidden=16", "warmup_steps=1", "log_every=1", "ckpt_every=100", "preview_every=0",
         "eval_every=0"]
HEAD = ["det_hidden=16", "map_hidden=8", "warmup_steps=1"]


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    """(shards, pre-training checkpoint) of a ring8 world prepared and pre-trained by hand, as a user would."""
    root = tmp_path_factory.mktemp("ring")
    generate(SynthOptions(out=str(root / "world"), workers=2, **WORLD))
    assert cli(["prep", "--dataroot", str(root / "world"), "--version", "v1.0-mini", "--out", str(root / "shards")]) == 0
    assert cli(["pretrain", "--shards", str(root / "shards"), "--out", str(root / "pt"), "--max-steps", "2", *MODEL]) == 0
    return root / "shards", root / "pt" / "checkpoints" / "last.pt"


def _de(out, shards, ck, *extra, task="detection"):
    return ["data-efficiency", "--task", task, "--shards", str(shards), "--arm", f"pt={ck}", "--epochs", "1",
            "--threads", "1", "--out", str(out), *HEAD, *extra]


def _numbers(out, name="results.json"):
    res = json.loads((out / name).read_text())
    return [(r["fraction"], r["init"], r["seed"], r["steps"], r[k]) for r in res["runs"] for k in ("clipped",)
            if k in r] or [(r["fraction"], r["init"], r["seed"], r["steps"], r["model_grid"]["bevfusion"]["miou"])
                           for r in res["runs"]]


def test_detection_and_map_on_a_users_shards(ring, tmp_path):
    shards, ck = ring
    out = tmp_path / "det"
    assert cli(_de(out, shards, ck, "--fractions", "0.5,1", "--seeds", "0,1")) == 0
    res = json.loads((out / "results.json").read_text())
    assert {(r["fraction"], r["init"], r["seed"]) for r in res["runs"]} == {
        (f, i, s) for f in (0.5, 1.0) for i in ("scratch", "pt") for s in (0, 1)}
    assert res["data"]["arms"] == {"pt": str(ck)} and res["data"]["eval_split"] == "mini_val"
    report = (out / "report.md").read_text()
    assert "Data: the shard folder" in report and "paired difference" in report and "95% interval" in report
    assert "val frames and 2 seeds" in report  # mAP is re-scored per frame ...
    assert "2 seeds (not re-scored by frame)" in report  # ... NDS over the seeds alone
    assert (out / "nds_vs_labels.png").stat().st_size > 1000
    for r in res["runs"]:  # the checkpoint's encoder settings, for scratch too
        cfg = json.loads((out / "finetune" / f"det_{r['fraction']:g}_{r['init']}_s{r['seed']}" / "config.json").read_text())
        assert cfg["grid_dims"] == [24, 24, 4] and cfg["input_size"] == [64, 36] and cfg["threads"] == 1
    # the map task on the same shards (they carry the map expansion's layers)
    mp = tmp_path / "map"
    assert cli(_de(mp, shards, ck, "--fractions", "1", "--seeds", "0,1", task="map")) == 0
    assert "lanes_IoU" in (mp / "report.md").read_text() and (mp / "miou_vs_labels.png").exists()


def test_same_numbers_twice_stale_pieces_made_again_plan_and_gather(ring, tmp_path):
    shards, ck = ring
    grid = ["--fractions", "1", "--seeds", "0"]
    a, b = tmp_path / "a", tmp_path / "b"
    assert cli(_de(a, shards, ck, *grid)) == 0
    assert cli(_de(b, shards, ck, *grid)) == 0
    assert _numbers(a) == _numbers(b)  # the same command, the same threads: the same numbers

    # a re-run keeps everything; a changed fine-tune config makes every fine-tune again, and nothing else
    made = {p.parent.name: p.stat().st_mtime_ns for p in (a / "finetune").glob("*/made_by.json")}
    assert cli(_de(a, shards, ck, *grid)) == 0
    assert made == {p.parent.name: p.stat().st_mtime_ns for p in (a / "finetune").glob("*/made_by.json")}
    assert cli(_de(a, shards, ck, *grid, "det_hidden=8")) == 0
    again = {p.parent.name: p.stat().st_mtime_ns for p in (a / "finetune").glob("*/made_by.json")}
    assert set(again) == set(made) and all(again[k] != made[k] for k in made)
    assert json.loads((a / "finetune" / "det_1_pt_s0" / "config.json").read_text())["det_hidden"] == 8

    # a plan of one command line per run, run line by line, then --gather: the local report's numbers
    c, plan = tmp_path / "c", tmp_path / "plan.txt"
    assert cli(_de(c, shards, ck, *grid, "--plan", str(plan))) == 0
    lines = plan.read_text().splitlines()
    assert len(lines) == 2 and all("--only" in line and "--plan" not in line for line in lines)
    assert cli(_de(c, shards, ck, *grid, "--gather")) == 2  # nothing finished yet: refused, naming what is missing
    for line in lines:
        words = shlex.split(line)
        assert words[:2] == ["visionpad", "data-efficiency"]
        assert cli(words[1:]) == 0
    assert cli(_de(c, shards, ck, *grid, "--plan", str(plan))) == 0 and plan.read_text() == ""  # nothing missing
    assert cli(_de(c, shards, ck, *grid, "--gather")) == 0
    assert _numbers(c) == _numbers(b)


def test_ray_tasks_rerun_a_killed_worker_and_give_the_local_report(ring, tmp_path):
    ray = pytest.importorskip("ray")
    from visionpad.train.data_efficiency.grid import attempts

    shards, ck = ring
    grid = ["--fractions", "1", "--seeds", "0"]
    local = tmp_path / "local"
    assert cli(_de(local, shards, ck, *grid)) == 0
    out = tmp_path / "ray"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    killed: list = []

    def kill_first_worker():  # the first run to start loses its worker process mid-run
        deadline = time.time() + 240
        while time.time() < deadline and not killed:
            for folder in (out / "finetune").glob("det_*"):
                seen = attempts(folder)
                if seen and (folder / "metrics.jsonl").exists():
                    os.kill(seen[0]["pid"], signal.SIGKILL)
                    killed.append(folder)
                    return
            time.sleep(0.05)

    t = threading.Thread(target=kill_first_worker)
    t.start()
    try:
        assert cli(_de(out, shards, ck, *grid, "--executor", "ray", "--ray-cpus", "1")) == 0
    finally:
        t.join()
        ray.shutdown()
    assert killed, "no run was seen running"
    tries = attempts(killed[0])
    assert len(tries) == 2 and tries[0]["pid"] != tries[1]["pid"]  # run again in another worker
    assert _numbers(out) == _numbers(local)
