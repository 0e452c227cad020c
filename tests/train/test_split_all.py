"""``--split all`` wherever a split is taken: every scene of the shards (a dataset without splits, one scene per
dataroot), for the dataset, depth evaluation and a detection fine-tune's evaluation."""

import json

from tests.train.test_finetune import TINY
from visionpad.cli.main import main
from visionpad.config import make_config
from visionpad.datasets import AdjacentFrameDataset
from visionpad.shards.index import read_index
from visionpad.train.finetune import run_finetune
from visionpad.train.pretrain import run_pretrain


def test_split_all_is_every_scene(det_shards, tmp_path):
    idx = read_index(det_shards)
    ds = AdjacentFrameDataset(str(det_shards), shuffle=False, offsets=(), split="all")
    assert sorted(ds.scene_names) == sorted(n for sh in idx.shards for n in sh.scene_names)
    assert len(ds) == idx.num_keyframes
    pt = tmp_path / "pt"
    run_pretrain(make_config("cpu-tiny", TINY + ["max_steps=1", "train_split=all"]), str(det_shards), str(pt))
    assert main(["evaluate", "--task", "depth", "--checkpoint", str(pt / "checkpoints" / "last.pt"), "--shards",
                 str(det_shards), "--split", "all", "--json", str(tmp_path / "depth.json")]) == 0
    assert json.loads((tmp_path / "depth.json").read_text())["samples"] == idx.num_keyframes
    ft = tmp_path / "ft"
    run_finetune(make_config("cpu-tiny", TINY + ["task=detection", "init=scratch", "max_steps=1", "train_split=all"]),
                 str(det_shards), str(ft))
    assert main(["evaluate", "--task", "detection", "--checkpoint", str(ft / "checkpoints" / "last.pt"), "--shards",
                 str(det_shards), "--split", "all", "--json", str(tmp_path / "det.json")]) == 0
    det = json.loads((tmp_path / "det.json").read_text())
    assert det["samples"] == idx.num_keyframes and "official" in det and det["split"] == "all"
