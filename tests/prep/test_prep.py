"""prep round trip against the devkit's own numbers, determinism, resume, and bad input."""

import json
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow as pa
import pytest
from tests.devkit_helpers import T_devkit

from visionpad.cli.main import main as cli_main
from visionpad.prep import PrepError, PrepOptions, run_prep
from visionpad.shards.dump import iter_dump
from visionpad.shards.index import read_index
from visionpad.shards.verify import verify
from visionpad.synth.gt import GT_DIR




def read_table(folder, kind):
    idx = read_index(folder)
    tables = []
    for sh in idx.shards:
        with pa.memory_map(str(folder / sh.files[kind].file), "r") as src:
            tables.append(pa.ipc.open_file(src).read_all())
    return pa.concat_tables(tables)


def test_every_value_equals_the_devkit(nusc, shards, synth_root):
    cams = read_table(shards, "cams").to_pylist()
    cam_sd = [sd for sd in nusc.sample_data if sd["sensor_modality"] == "camera"]
    assert len(cams) == len(cam_sd)
    for row in cams:
        sd = nusc.get("sample_data", row["token"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = nusc.get("ego_pose", sd["ego_pose_token"])
        scene = nusc.get("scene", nusc.get("sample", sd["sample_token"])["scene_token"])
        assert row["scene_token"] == scene["token"] and row["scene_name"] == scene["name"]
        assert row["sample_token"] == sd["sample_token"] and row["channel"] == sd["channel"]
        assert row["timestamp_us"] == sd["timestamp"] and row["is_key_frame"] == sd["is_key_frame"]
        assert row["prev_token"] == sd["prev"] and row["next_token"] == sd["next"]
        if sd["prev"]:
            assert row["prev_gap_us"] == sd["timestamp"] - nusc.get("sample_data", sd["prev"])["timestamp"]
        else:
            assert row["prev_gap_us"] == -1
        np.testing.assert_allclose(np.reshape(row["K"], (3, 3)), cs["camera_intrinsic"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.reshape(row["T_ego_cam"], (4, 4)), T_devkit(cs), atol=1e-12)
        np.testing.assert_allclose(np.reshape(row["T_global_ego"], (4, 4)), T_devkit(ep), atol=1e-9)
        assert row["jpeg"] == (synth_root / sd["filename"]).read_bytes()
        assert (row["width"], row["height"]) == (sd["width"], sd["height"])


def test_keyframes_equal_the_devkit(nusc, shards, synth_root):
    kfs = read_table(shards, "keyframes").to_pylist()
    assert len(kfs) == len(nusc.sample)
    for row in kfs:
        s = nusc.get("sample", row["sample_token"])
        lid = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
        pts = np.frombuffer(row["points"], np.float32).reshape(-1, 5)
        np.testing.assert_array_equal(pts, np.fromfile(synth_root / lid["filename"], np.float32).reshape(-1, 5))
        np.testing.assert_allclose(np.reshape(row["lidar_T_ego_lidar"], (4, 4)),
                                   T_devkit(nusc.get("calibrated_sensor", lid["calibrated_sensor_token"])), atol=1e-12)
        assert sorted(b["token"] for b in row["boxes"]) == sorted(s["anns"])
        for b in row["boxes"]:
            a = nusc.get("sample_annotation", b["token"])
            assert b["category"] == a["category_name"]
            np.testing.assert_allclose(b["center"], a["translation"])
            np.testing.assert_allclose(b["size_wlh"], a["size"])
            np.testing.assert_allclose(b["velocity"], nusc.box_velocity(b["token"]), equal_nan=True)


def test_no_pair_crosses_a_scene(shards):
    cams = read_table(shards, "cams").to_pylist()
    scene_of = {r["token"]: r["scene_token"] for r in cams}
    for r in cams:
        for nb in (r["prev_token"], r["next_token"]):
            if nb:
                assert scene_of[nb] == r["scene_token"]
    idx = read_index(shards)
    seen = [t for sh in idx.shards for t in sh.scenes]
    assert len(seen) == len(set(seen))  # whole scenes per shard


def test_one_and_two_workers_byte_identical(synth_root, shards, tmp_path):
    run_prep(PrepOptions(dataroot=str(synth_root), out=str(tmp_path / "w2"), shard_size_mb=0.001, workers=2))
    a = json.loads((shards / "index.json").read_text())
    b = json.loads((tmp_path / "w2" / "index.json").read_text())
    assert len(a["shards"]) >= 3 and a == b
    for sh in a["shards"]:
        for f in sh["files"].values():
            assert (shards / f["file"]).read_bytes() == (tmp_path / "w2" / f["file"]).read_bytes()


def test_kill_during_prep_then_resume_gives_same_index(synth_root, shards, tmp_path):
    out = tmp_path / "killed"
    code = ("from visionpad.prep import PrepOptions, run_prep; "
            f"run_prep(PrepOptions(dataroot={str(synth_root)!r}, out={str(out)!r}, shard_size_mb=0.001))")
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 120
    while time.time() < deadline and not (out.exists() and list(out.glob("*.done.json"))):
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_done = len(list(out.glob("*.done.json")))
    assert not (out / "index.json").exists(), "the run finished before the kill: the test did not test"
    assert n_done >= 1
    summary = run_prep(PrepOptions(dataroot=str(synth_root), out=str(out), shard_size_mb=0.001))
    assert summary["reused_shards"] >= 1
    assert json.loads((out / "index.json").read_text()) == json.loads((shards / "index.json").read_text())
    assert not list(out.glob(".*.tmp.*"))


def test_verify_catches_a_flipped_byte(shards, tmp_path):
    copy = tmp_path / "s"
    shutil.copytree(shards, copy)
    assert verify(copy) == []
    f = sorted(copy.glob("*.cams.arrow"))[0]
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))
    problems = verify(copy)
    assert len(problems) == 1 and f.name in problems[0] and "sha256" in problems[0]
    assert cli_main(["shards", "verify", str(copy)]) == 1
    # files checked on several threads: the same problems in the same (index) order as one at a time
    g = sorted(copy.glob("*.keyframes.arrow"))[-1]
    g.write_bytes(g.read_bytes()[:-3])
    many, one = verify(copy, workers=4), verify(copy, workers=1)
    assert many == one and len(many) == 2 and f.name in many[0] and g.name in many[1]


def test_corrupt_jpeg_is_rejected_and_listed(synth_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(synth_root, root, ignore=shutil.ignore_patterns(GT_DIR))
    victim = sorted((root / "sweeps" / "CAM_FRONT").glob("*.jpg"))[3]
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])  # truncated
    out = tmp_path / "s"
    summary = run_prep(PrepOptions(dataroot=str(root), out=str(out)))
    rej = [json.loads(l) for l in (out / "rejected.jsonl").read_text().splitlines()]
    assert summary["rejected"] == 1 and len(rej) == 1
    assert rej[0]["filename"].endswith(victim.name) and "truncated" in rej[0]["reason"]
    tokens = {r["token"] for r in iter_dump(out)}
    assert rej[0]["token"] not in tokens
    with pytest.raises(PrepError, match="--strict"):
        run_prep(PrepOptions(dataroot=str(root), out=str(tmp_path / "strict"), strict=True))


def test_missing_files_fail_preflight_with_exact_count(synth_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(synth_root, root, ignore=shutil.ignore_patterns(GT_DIR))
    gone = sorted((root / "sweeps" / "CAM_BACK").glob("*.jpg"))[:3] + sorted((root / "samples" / "LIDAR_TOP").glob("*"))[:1]
    for p in gone:
        p.unlink()
    out = tmp_path / "s"
    with pytest.raises(PrepError, match=r"preflight: 4 file\(s\)"):
        run_prep(PrepOptions(dataroot=str(root), out=str(out)))
    assert not list(out.glob("*.arrow")) and not (out / "index.json").exists()


def test_bad_dataroot_and_version_give_clear_errors(synth_root, tmp_path, capsys):
    assert cli_main(["prep", "--dataroot", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "is not a directory" in capsys.readouterr().err
    assert cli_main(["prep", "--dataroot", str(synth_root), "--version", "v1.0-trainval", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "v1.0-trainval" in err and "v1.0-mini" in err
    assert cli_main(["prep", "--dataroot", str(synth_root), "--split", "nosuch", "--out", str(tmp_path / "o")]) == 2
    assert "unknown split" in capsys.readouterr().err


def test_split_filter_uses_devkit_splits(synth_root, tmp_path):
    from nuscenes.utils.splits import create_splits_scenes

    run_prep(PrepOptions(dataroot=str(synth_root), out=str(tmp_path / "v"), split="mini_val"))
    idx = read_index(tmp_path / "v")
    names = {n for sh in idx.shards for n in sh.scene_names}
    assert names == set(create_splits_scenes()["mini_val"])


def test_resize_adjusts_intrinsics(synth_root, tmp_path):
    import cv2

    run_prep(PrepOptions(dataroot=str(synth_root), out=str(tmp_path / "r"), split="mini_val", image_size=(32, 18)))
    row = read_table(tmp_path / "r", "cams").slice(0, 1).to_pylist()[0]
    img = cv2.imdecode(np.frombuffer(row["jpeg"], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (18, 32, 3) and (row["width"], row["height"]) == (32, 18)
    # K' = scale_K(K, 0.5, 0.5): fx halves, cx' = 0.5 * (cx + 0.5) - 0.5
    from nuscenes.nuscenes import NuScenes

    n = NuScenes("v1.0-mini", str(synth_root), verbose=False)
    K0 = np.array(n.get("calibrated_sensor", n.get("sample_data", row["token"])["calibrated_sensor_token"])["camera_intrinsic"])
    K = np.reshape(row["K"], (3, 3))
    assert K[0, 0] == pytest.approx(K0[0, 0] / 2) and K[0, 2] == pytest.approx(0.5 * (K0[0, 2] + 0.5) - 0.5)


def test_cli_help_for_every_command(capsys):
    from visionpad.cli.main import COMMANDS

    with pytest.raises(SystemExit) as e:
        cli_main(["--help"])
    assert e.value.code == 0
    for name in COMMANDS:
        with pytest.raises(SystemExit) as e:
            cli_main([name, "--help"])
        assert e.value.code == 0
        assert len(capsys.readouterr().out) > 100


def test_shards_info_and_dump_cli(shards, capsys):
    assert cli_main(["shards", "info", str(shards)]) == 0
    assert "total" in capsys.readouterr().out
    assert cli_main(["shards", "dump", str(shards)]) == 0
    lines = capsys.readouterr().out.splitlines()
    first = json.loads(lines[0])
    assert {"token", "scene", "channel", "timestamp_us", "is_key_frame", "prev_token", "next_token",
            "K", "T_ego_cam", "T_global_ego"} <= set(first)
    assert np.array(first["T_ego_cam"]).shape == (4, 4)


def test_a_split_of_the_dataroots_splits_json_works_in_prep_and_the_dataset_alike(synth_root, tmp_path):
    """One resolve_split: a name in <dataroot>/<version>/splits.json selects the same scenes in prep, in the
    dataset (and so in evaluate --split); an unknown name is one error naming both sources."""
    import json
    import shutil

    from visionpad.datasets import AdjacentFrameDataset

    root = tmp_path / "root"
    shutil.copytree(synth_root, root, ignore=shutil.ignore_patterns(GT_DIR, "samples", "sweeps"))
    for d in ("samples", "sweeps"):  # the blobs are only linked
        (root / d).symlink_to(synth_root / d)
    names = sorted(s["name"] for s in json.loads((root / "v1.0-mini" / "scene.json").read_text()))
    mine = names[1:3]
    (root / "v1.0-mini" / "splits.json").write_text(json.dumps({"my_split": mine}))
    run_prep(PrepOptions(dataroot=str(root), out=str(tmp_path / "all"), follow_links=True))
    run_prep(PrepOptions(dataroot=str(root), out=str(tmp_path / "mine"), split="my_split", follow_links=True))
    idx = read_index(tmp_path / "mine")
    assert sorted(n for sh in idx.shards for n in sh.scene_names) == mine
    ds = AdjacentFrameDataset(str(tmp_path / "all"), offsets=(), split="my_split", verify="size")
    assert sorted(ds.scene_names) == mine
    with pytest.raises(ValueError, match="unknown split 'nosuch': not a devkit split .* nor in .*splits.json"):
        AdjacentFrameDataset(str(tmp_path / "all"), offsets=(), split="nosuch", verify="size")




def test_reprep_with_fewer_shards_leaves_only_listed_files_and_out_must_be_a_folder(synth_root, tmp_path):
    out = tmp_path / "s"
    run_prep(PrepOptions(dataroot=str(synth_root), out=str(out), shard_size_mb=0.001))  # one scene per shard
    many = sorted(p.name for p in out.glob("shard-*.arrow"))
    run_prep(PrepOptions(dataroot=str(synth_root), out=str(out)))                         # one shard
    idx = read_index(out)
    listed = {f.file for sh in idx.shards for f in sh.files.values()}
    left = {p.name for p in out.glob("shard-*.arrow")}
    assert len(many) > 2 and left == listed and len(left) == 2
    assert {p.name.split(".")[0] for p in out.glob("shard-*.done.json")} == {sh.name for sh in idx.shards}
    (tmp_path / "file").write_text("x")
    with pytest.raises(PrepError, match="is a file, not a folder"):
        run_prep(PrepOptions(dataroot=str(synth_root), out=str(tmp_path / "file")))
