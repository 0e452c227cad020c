"""The keys and rules for other rigs on the session's nuScenes-rig shards: ``cameras``, ``max_gap_ms``, the
mixed-size rule's K, split defaults of versions the devkit does not know, and ``backbone_init`` through a run."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from visionpad.config import ConfigError, make_config
from visionpad.datasets import AdjacentFrameDataset
from visionpad.datasets.sampling import DEFAULT_MAX_GAP_US, auto_max_gap_us
from visionpad.shards.errors import SplitError
from visionpad.shards.splits import resolve_train_split

TINY = ["input_size=(64,36)", "render_size=(48,27)", "grid_dims=(24,24,4)", "voxel_channels=8", "feat_channels=8",
        "vel_hidden=8", "gs_hidden=16", "warmup_steps=1", "log_every=1", "ckpt_every=100", "preview_every=0"]


def test_camera_subset_in_reference_order(shards):
    ds = AdjacentFrameDataset(str(shards), shuffle=False, cameras=("CAM_BACK", "CAM_FRONT_LEFT", "CAM_FRONT"))
    assert ds.channels == ["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_BACK"]
    s = next(iter(ds))
    assert s["channel"] == ds.channels and s["images"].shape[0] == 3
    full = AdjacentFrameDataset(str(shards), shuffle=False)
    f = next(iter(full))
    assert f["token"][0] == s["token"][0] and f["token"][3] == s["token"][2]  # the same images, a subset of them
    with pytest.raises(ValueError, match=r"cameras: CAM_FRONT_ZOOMED not in .* \(its cameras: CAM_FRONT, "):
        AdjacentFrameDataset(str(shards), cameras=("CAM_FRONT_ZOOMED",))
    cfg = make_config("cpu-tiny", ["cameras=CAM_FRONT, CAM_BACK"])
    assert cfg.camera_names() == ("CAM_FRONT", "CAM_BACK")
    with pytest.raises(ConfigError, match="cameras"):
        make_config("cpu-tiny", ["cameras=CAM_FRONT,CAM_FRONT"])


def test_max_gap_default_and_key(shards):
    ds = AdjacentFrameDataset(str(shards), shuffle=False)
    assert ds.max_gap_us == DEFAULT_MAX_GAP_US == auto_max_gap_us(ds.src.meta)  # sweeps: 200 ms
    assert make_config("cpu-tiny", []).max_gap_us() is None
    assert make_config("cpu-tiny", ["max_gap_ms=120"]).max_gap_us() == 120_000
    short = AdjacentFrameDataset(str(shards), shuffle=False, max_gap_us=120_000)
    m = ds.src.meta
    gaps = m.timestamp_us[short.adj_rows[:, 1, 0]] - m.timestamp_us[short.cur_rows[:, 0]]
    assert gaps.max() <= 120_000 and len(short.cur_rows) <= len(ds.cur_rows)


def test_auto_gap_of_key_frame_only_meta():
    class Meta:  # one camera at 5 Hz key frames with jitter, the Lyft case
        is_key_frame = np.ones(6, bool)
        timestamp_us = np.array([0, 200_300, 399_800, 600_000, 800_200, 1_000_100])
        next_row = np.array([1, 2, 3, 4, 5, -1])

    assert auto_max_gap_us(Meta) == int(round(1.5 * np.median(np.diff(Meta.timestamp_us))))


def _custom_version(shards, tmp_path, splits):
    dst = tmp_path / "custom"
    shutil.copytree(shards, dst)
    idx = json.loads((dst / "index.json").read_text())
    idx["source"]["version"] = "v1.01-train"
    idx["source"]["splits"] = splits
    (dst / "index.json").write_text(json.dumps(idx))
    return dst


def test_version_without_split_information_needs_a_choice(shards, tmp_path):
    dst = _custom_version(shards, tmp_path, None)
    with pytest.raises(SplitError, match=r"version 'v1.01-train' has no train split .* train_split=all"):
        resolve_train_split("", str(dst))
    assert resolve_train_split("all", str(dst)) is None
    names = sorted(json.loads((shards / "index.json").read_text())["shards"][0]["scene_names"])
    both = _custom_version(shards, tmp_path / "b", {"train": names, "val": names[:1]})
    with pytest.raises(SplitError, match="share 1 scene"):
        resolve_train_split("", str(both))


def test_backbone_init_through_a_run(shards, tmp_path):
    from visionpad.model.backbone import ConvNeXt
    from visionpad.train.checkpoint import load_checkpoint
    from visionpad.train.pretrain import run_pretrain

    cfg = make_config("cpu-tiny", TINY)
    torch.manual_seed(123)
    weights = ConvNeXt(cfg.backbone_depths, cfg.backbone_dims).state_dict()
    fb = {"model": {k.replace("stem.", "downsample_layers.0.") if k.startswith("stem.") else k: v
                    for k, v in weights.items() if k.startswith("stem.")}}
    for k, v in weights.items():  # facebook names for the rest
        if not k.startswith("stem."):
            k = k.replace(".blocks.", ".").replace("conv_dw", "dwconv").replace("mlp.fc1", "pwconv1")
            k = k.replace("mlp.fc2", "pwconv2")
            if ".downsample." in k:
                i, j = k.split(".")[1], k.split(".")[3]
                k = f"downsample_layers.{i}.{j}." + ".".join(k.split(".")[4:])
            fb["model"][k] = v
    torch.save(fb, tmp_path / "imagenet.pth")
    run = tmp_path / "run"
    run_pretrain(make_config("cpu-tiny", TINY + ["max_steps=1", "lr=1e-9", "train_split=all",
                                               f"backbone_init={tmp_path / 'imagenet.pth'}"]), str(shards), str(run))
    rep = json.loads((run / "backbone_init.json").read_text())
    assert rep["naming"] == "facebook" and rep["loaded_fraction"] == 1.0 and rep["missing"] == []
    got = load_checkpoint(run / "checkpoints" / "last.pt")["model"]
    for k, v in weights.items():  # one step at lr 1e-9 leaves the loaded weights where they were
        torch.testing.assert_close(got[f"backbone.{k}"], v, rtol=0, atol=1e-6)
    with pytest.raises(ConfigError, match="backbone_init"):
        make_config("cpu-tiny", ["task=detection", "init=runs/pt/last.pt", "backbone_init=x.pth"])
