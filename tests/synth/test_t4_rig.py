"""``visionpad synth --rig t4``: a collection of T4-layout datasets (one dataroot per scene, tables in
``annotation/``, files under ``data/<CHANNEL>/``, LIDAR_CONCAT at every key frame, key frames only at 10 Hz, T4
category names, one ego pose per frame shared by every sensor) that the devkit reads; one prep of the collection
makes one shard folder whose key frames all carry their LIDAR_CONCAT points and one pose for every camera;
pre-training on it and depth evaluation over every scene score against them."""

import json

import pytest

from visionpad.cli.main import main as cli
from visionpad.shards.index import read_index
from visionpad.synth import SynthOptions, generate
from visionpad.synth.t4 import T4_CATEGORIES, T4_LIDAR, T4_VERSION

MODEL = ["input_size=(64,36)", "render_size=(48,27)", "grid_dims=(24,24,4)", "voxel_channels=8", "feat_channels=8",
         "vel_hidden=8", "gs_hidden=16", "warmup_steps=1", "log_every=1", "ckpt_every=100", "preview_every=0",
         "eval_every=0"]


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    root = tmp_path_factory.mktemp("t4")
    generate(SynthOptions(out=str(root / "c"), rig="t4", scenes=3, seconds=1.0, width=64, height=36, supersample=1,
                          occ_min=(-8.0, -8.0, -2.0), occ_max=(8.0, 8.0, 4.0), occ_voxel=2.0))
    return root


def test_the_t4_layout_is_what_the_devkit_reads(collection):
    from nuscenes.nuscenes import NuScenes

    datasets = sorted(p for p in (collection / "c").iterdir())
    assert len(datasets) == 3 and not (collection / "c" / ".nuscenes-layout").exists()
    for d in datasets:
        root = d / "0"
        assert sorted(p.name for p in root.iterdir()) == ["annotation", "data", "maps"]
        nusc = NuScenes(T4_VERSION, str(root), verbose=False)
        assert len(nusc.scene) == 1
        lidar = [s["channel"] for s in nusc.sensor if s["modality"] == "lidar"]
        assert lidar == [T4_LIDAR]
        assert all(sd["is_key_frame"] and sd["filename"].startswith("data/") for sd in nusc.sample_data)
        assert all((root / sd["filename"]).is_file() for sd in nusc.sample_data)
        for s in nusc.sample:       # every key frame (10 Hz) has its LIDAR_CONCAT sweep and every camera
            assert T4_LIDAR in s["data"] and len(s["data"]) == 7
            # one ego pose per frame, shared by every sensor's record of it
            assert len({nusc.get("sample_data", t)["ego_pose_token"] for t in s["data"].values()}) == 1
        assert len(nusc.ego_pose) == len(nusc.sample)
        gaps = sorted({b["timestamp"] - a["timestamp"] for a, b in zip(nusc.sample, nusc.sample[1:])})
        assert gaps == [100_000]
        names = {c["name"] for c in nusc.category}
        renamed = {c for c, t4 in T4_CATEGORIES.items() if c != t4}
        assert names <= set(T4_CATEGORIES.values()) and not names & renamed   # no nuScenes name left
    # the example class map names every T4 category, as the devkit's mapping treats the nuScenes ones
    from nuscenes.eval.detection.utils import category_to_detection_name

    class_map = json.loads(open("docs/examples/t4_class_map.json").read())
    assert {T4_CATEGORIES[c]: category_to_detection_name(c) for c in T4_CATEGORIES} == class_map


def test_a_t4_collection_becomes_one_shard_folder_and_scores_depth_against_its_lidar(collection, tmp_path, capsys):
    import pyarrow as pa

    shards = tmp_path / "shards"
    assert cli(["prep", "--collection", str(collection / "c"), "--out", str(shards)]) == 0
    idx = read_index(shards)
    assert len(idx.sources) == 3 and {s.version for s in idx.sources} == {T4_VERSION}
    rows = [r for sh in idx.shards for r in pa.ipc.open_file(str(shards / sh.files["keyframes"].file)).read_all()
            .select(["lidar_token", "num_points"]).to_pylist()]
    assert len(rows) == idx.num_keyframes == 30 and all(r["lidar_token"] and r["num_points"] > 100 for r in rows)
    lidar_pose = {r["sample_token"]: r["lidar_T_global_ego"] for sh in idx.shards for r in pa.ipc.open_file(
        str(shards / sh.files["keyframes"].file)).read_all().select(["sample_token", "lidar_T_global_ego"]).to_pylist()}
    cams = [r for sh in idx.shards for r in pa.ipc.open_file(str(shards / sh.files["cams"].file)).read_all()
            .select(["sample_token", "T_global_ego"]).to_pylist()]
    assert len(cams) == 6 * 30 and all(r["T_global_ego"] == lidar_pose[r["sample_token"]] for r in cams)  # one pose
    assert cli(["pretrain", "--shards", str(shards), "--out", str(tmp_path / "pt"), "--max-steps", "2", "--threads", "1",
                "train_split=all", *MODEL]) == 0
    capsys.readouterr()
    assert cli(["evaluate", "--task", "pretrain", "--checkpoint", str(tmp_path / "pt" / "checkpoints" / "last.pt"),
                "--shards", str(shards), "--split", "all"]) == 0
    out = capsys.readouterr().out
    assert "depth_lidar (180 images" in out and "abs_rel" in out
