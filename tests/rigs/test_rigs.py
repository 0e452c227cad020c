"""Rigs other than the nuScenes six, written by ``synth --rig`` and read through the devkit like any dataroot:
prep -> dataset -> pre-training -> render -> evaluate -> a detection fine-tune and its devkit score, on each."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pyarrow as pa
import pytest
import torch

from visionpad.cli.main import main as cli
from visionpad.datasets import AdjacentFrameDataset
from visionpad.geometry.camera import scale_K
from visionpad.shards.index import read_index
from visionpad.synth import SynthOptions, generate
from visionpad.synth.rig import RIGS

BASE = dict(scenes=4, seconds=1.5, width=64, height=36, seed=5, supersample=1, drop_prob=0.05, occ3d=False, all_classes=True,
            occ_min=(-8.0, -8.0, -2.0), occ_max=(8.0, 8.0, 4.0), occ_voxel=2.0)
VERSION = {"ring8": "v1.0-mini", "mixed": "v1.0-mini", "keyframes": "v1.01-train"}
MODEL = ["input_size=(64,36)", "render_size=(48,27)", "grid_dims=(24,24,4)", "voxel_channels=8", "feat_channels=8",
         "vel_hidden=8", "gs_hidden=16", "det_hidden=16", "warmup_steps=1", "log_every=1", "ckpt_every=100",
         "preview_every=1", "eval_every=0"]


@pytest.fixture(scope="module", params=sorted(VERSION))
def rig(request, tmp_path_factory):
    name = request.param
    root = tmp_path_factory.mktemp(f"rig-{name}")
    generate(SynthOptions(out=str(root / "world"), version=VERSION[name], rig=name, workers=2, **BASE))
    assert cli(["prep", "--dataroot", str(root / "world"), "--version", VERSION[name], "--out",
                str(root / "shards")]) == 0
    return name, root


def _cams(shards):
    rows = []
    for sh in read_index(shards).shards:
        with pa.memory_map(str(shards / sh.files["cams"].file), "r") as src:
            rows += pa.ipc.open_file(src).read_all().to_pylist()
    return rows


def test_shards_keep_each_cameras_size_and_order(rig):
    name, root = rig
    r = RIGS[name]
    rows = _cams(root / "shards")
    want = {"ring8": [f"CAMERA_{i}" for i in range(8)],
            "mixed": ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
                      "CAM_FRONT_ZOOMED"],
            "keyframes": ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
                          "CAM_BACK_RIGHT"]}[name]
    ds = AdjacentFrameDataset(str(root / "shards"), shuffle=False)
    assert ds.channels == want
    for row in rows:
        w, h = r.image_size(row["channel"], BASE["width"], BASE["height"])
        assert (row["width"], row["height"]) == (w, h)
        assert row["jpeg"][:2] == b"\xff\xd8"  # PNG sources are stored as JPEG
        img = cv2.imdecode(np.frombuffer(row["jpeg"], np.uint8), cv2.IMREAD_COLOR)
        assert img.shape[:2] == (h, w)
        np.testing.assert_allclose(np.array(row["K"]).reshape(3, 3), r.intrinsics(row["channel"], 64, 36), rtol=1e-9)
    if name == "mixed":
        assert len({(row["width"], row["height"]) for row in rows}) == 2
        fx = {row["channel"]: row["K"][0] for row in rows}
        assert fx["CAM_FRONT_ZOOMED"] > 3 * fx["CAM_FRONT"]
    if name == "keyframes":
        assert all(row["is_key_frame"] for row in rows)
        world = json.loads((root / "world" / VERSION[name] / "sample_data.json").read_text())
        raw = {sd["token"]: sd["timestamp"] for sd in world}
        assert all(isinstance(raw[row["token"]], float) for row in rows)
        assert all(row["timestamp_us"] == round(raw[row["token"]]) for row in rows)


def test_dataset_batches_the_rig(rig):
    """Every camera at one size, K following its own resize; adjacent frames along each camera's own chain (on a
    key-frame-only rig: the neighbouring key frames, dt what the timestamps say)."""
    name, root = rig
    ds = AdjacentFrameDataset(str(root / "shards"), shuffle=False, decode_min_size=None, missing="mask")
    s = next(iter(ds))
    V = len(ds.channels)
    assert s["images"].shape[:2] == (V, 3) and s["channel"] == ds.channels
    m = ds.src.meta
    rows = ds.cur_rows[0]
    W, H = int(m.width[rows[0]]), int(m.height[rows[0]])  # the rule: the reference camera's size
    assert s["images"].shape[2:] == (H, W)
    for v, r in enumerate(rows):
        want = scale_K(m.K[r], W / int(m.width[r]), H / int(m.height[r]))
        torch.testing.assert_close(s["K"][v].double(), torch.from_numpy(want), rtol=1e-6, atol=1e-5)
        img = cv2.imdecode(np.frombuffer(ds.src.jpeg(int(m.shard[r]), int(m.row[r])), np.uint8), cv2.IMREAD_COLOR)
        if img.shape[:2] != (H, W):
            img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA if W * H < img.size // 3 else cv2.INTER_LINEAR)
        ref = torch.from_numpy(img[..., ::-1].copy()).permute(2, 0, 1).float() / 255
        torch.testing.assert_close(s["images"][v], ref)
    a = s["adjacent"][1]
    for v, r in enumerate(rows):
        nxt = int(m.next_row[r])
        if bool(a["valid"][v]):
            assert nxt >= 0 and abs(float(a["dt_s"][v]) - (m.timestamp_us[nxt] - m.timestamp_us[r]) / 1e6) < 1e-6
            if name == "keyframes":
                assert bool(m.is_key_frame[nxt]) and 0.19 < float(a["dt_s"][v]) < 0.21
    assert bool(a["valid"].any())


def test_prep_pretrain_render_evaluate_finetune(rig, tmp_path):
    name, root = rig
    shards = str(root / "shards")
    run = tmp_path / "pt"
    assert cli(["pretrain", "--shards", shards, "--out", str(run), "--max-steps", "2", *MODEL]) == 0
    scenes = json.loads((run / "scenes.json").read_text())["scene_names"]
    idx = read_index(shards)
    if name == "keyframes":  # the dataroot's own splits.json: its train scenes only
        assert set(scenes) == set(idx.source.splits["train"]) and not set(scenes) & set(idx.source.splits["val"])
    assert list((run / "previews").glob("*.png"))
    ck = str(run / "checkpoints" / "last.pt")
    val = "val" if name == "keyframes" else "mini_val"
    assert cli(["render", "--checkpoint", ck, "--shards", shards, "--out", str(tmp_path / "r"), "--split", val,
                "--max-samples", "1"]) == 0
    listed = list(csv.DictReader((tmp_path / "r" / "index.csv").open()))
    assert sorted({x["channel"] for x in listed}) == sorted(AdjacentFrameDataset(shards).channels)
    assert all((tmp_path / "r" / x["png"]).is_file() for x in listed)
    assert cli(["evaluate", "--task", "depth", "--checkpoint", ck, "--shards", shards, "--split", val,
                "--json", str(tmp_path / "depth.json")]) == 0
    depth = json.loads((tmp_path / "depth.json").read_text())
    assert depth["depth_exact"]["images"] > 0 and depth["samples"] > 0
    ft = tmp_path / "ft"
    cmap = tmp_path / "classes.json"  # trucks counted as cars, barriers left out
    cmap.write_text(json.dumps({"vehicle.truck": "car", "movable_object.barrier": None}))
    assert cli(["finetune", "--task", "detection", "--shards", shards, "--out", str(ft), "--init", ck,
                "--max-steps", "2", "--class-map", str(cmap), *MODEL]) == 0
    assert cli(["evaluate", "--task", "detection", "--checkpoint", str(ft / "checkpoints" / "last.pt"), "--shards",
                shards, "--split", val, "--json", str(tmp_path / "det.json")]) == 0
    det = json.loads((tmp_path / "det.json").read_text())
    gt = det["official"]["gt_boxes_per_class"]
    world = {c["token"]: c["name"] for c in json.loads((root / "world" / VERSION[name] / "category.json").read_text())}
    inst = {i["token"]: world[i["category_token"]] for i in
            json.loads((root / "world" / VERSION[name] / "instance.json").read_text())}
    cats = {inst[a["instance_token"]] for a in
            json.loads((root / "world" / VERSION[name] / "sample_annotation.json").read_text())}
    assert {"vehicle.truck", "movable_object.barrier"} <= cats  # the map has something to do
    assert 0 <= det["official"]["nds"] <= 1 and gt["car"] > 0 and gt["truck"] == 0 and gt["barrier"] == 0


def test_the_nuscenes_rig_is_the_real_one():
    """The default rig's cameras are the n015 calibration at every size (what the world wrote before rigs)."""
    from visionpad.conventions import CAMERA_CHANNELS
    from visionpad.synth import rig

    r = RIGS["nuscenes"]
    assert tuple(r.cameras) == CAMERA_CHANNELS and (r.camera_hz, r.keyframe_hz, r.fileformat) == (12, 2, "jpg")
    for ch in CAMERA_CHANNELS:
        for w, h in ((320, 180), (64, 36), (1600, 900)):
            assert r.image_size(ch, w, h) == (w, h)
            np.testing.assert_array_equal(r.intrinsics(ch, w, h), rig.intrinsics(ch, w, h))
    assert [r.camera_tick(i) for i in range(13)] == [rig.camera_tick(i) for i in range(13)]
    ring = RIGS["ring8"]
    yaws = [np.degrees(np.arctan2(*rig_forward(ring, ch)[[1, 0]])) % 360 for ch in ring.cameras]
    np.testing.assert_allclose(yaws, np.arange(0, 360, 45), atol=1e-9)


def rig_forward(r, ch):
    """The camera's optical axis (its z) in the ego frame."""
    from visionpad.geometry.poses import quat_to_rotmat_np

    return quat_to_rotmat_np(np.asarray(r.cameras[ch].rotation))[:, 2]
