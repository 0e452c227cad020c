"""The LiDAR channel of every key frame comes from the sensor table: LIDAR_TOP when there, else the only lidar
sensor (T4's LIDAR_CONCAT), a choice with --lidar when there are several, or several merged into the first one's
frame; a dataset without one is said so at prep and by the depth evaluation."""

import json
import logging
import shutil

import numpy as np
import pyarrow as pa
import pytest

from visionpad.geometry.poses import invert_rigid_np, pose_matrix_np
from visionpad.prep import PrepError, PrepOptions, run_prep
from visionpad.shards.index import read_index


def _points(out) -> list[int]:
    n = []
    for sh in read_index(out).shards:
        with pa.memory_map(str(out / sh.files["keyframes"].file)) as f:
            n += pa.ipc.open_file(f).read_all().column("num_points").to_pylist()
    return n


def _root(synth_root, tmp_path, rename=None, extra=None, modality=None):
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    p = root / "v1.0-mini" / "sensor.json"
    sensors = json.loads(p.read_text())
    for s in sensors:
        if s["channel"] == "LIDAR_TOP":
            s["channel"] = rename or s["channel"]
            s["modality"] = modality or s["modality"]
    if extra:
        sensors.append({"token": "f" * 32, "channel": extra, "modality": "lidar"})
    p.write_text(json.dumps(sensors))
    return root


def test_the_only_lidar_sensor_is_taken_whatever_its_name(synth_root, tmp_path):
    out = tmp_path / "s"
    run_prep(PrepOptions(dataroot=str(_root(synth_root, tmp_path, rename="LIDAR_CONCAT")), out=str(out), workers=1))
    pts = _points(out)
    assert pts and all(n > 0 for n in pts)


def test_several_lidar_sensors_need_a_choice(synth_root, tmp_path):
    root = _root(synth_root, tmp_path, rename="LIDAR_CONCAT", extra="LIDAR_FRONT")
    with pytest.raises(PrepError, match="2 lidar sensors \\(LIDAR_CONCAT, LIDAR_FRONT\\).*--lidar.*--lidar A,B"):
        run_prep(PrepOptions(dataroot=str(root), out=str(tmp_path / "a"), workers=1))
    run_prep(PrepOptions(dataroot=str(root), out=str(tmp_path / "b"), workers=1, lidar="LIDAR_CONCAT"))
    assert all(n > 0 for n in _points(tmp_path / "b"))
    with pytest.raises(PrepError, match="--lidar LIDAR_X: not among the lidar sensors"):
        run_prep(PrepOptions(dataroot=str(root), out=str(tmp_path / "c"), workers=1, lidar="LIDAR_X"))


def test_a_dataset_without_lidar_is_said_so(synth_root, tmp_path, caplog, capsys):
    root = _root(synth_root, tmp_path, modality="radar")
    out = tmp_path / "s"
    with caplog.at_level(logging.WARNING):
        run_prep(PrepOptions(dataroot=str(root), out=str(out), workers=1))
    assert "lists no lidar sensor" in caplog.text and all(n == 0 for n in _points(out))
    from tests.train.test_finetune import TINY
    from visionpad.cli.main import main
    from visionpad.config import make_config
    from visionpad.train.pretrain import run_pretrain

    run_pretrain(make_config("cpu-tiny", TINY + ["max_steps=1", "train_split=all"]), str(out),
                 str(tmp_path / "pt"))
    capsys.readouterr()
    assert main(["evaluate", "--task", "depth", "--checkpoint", str(tmp_path / "pt" / "checkpoints" / "last.pt"),
                 "--shards", str(out), "--split", "all"]) == 0
    assert "no LiDAR points in these key frames" in capsys.readouterr().out


def _second_lidar(synth_root, tmp_path) -> tuple[object, np.ndarray]:
    """A copy of the world with a second LiDAR, LIDAR_FRONT, mounted elsewhere (its own calibration, a yaw of 30
    degrees and an offset) that sees exactly LIDAR_TOP's points at every key frame (written in its own frame), and at
    the even key frames its own ego pose record (the same pose, as a T4-style shared pose is not required)."""
    root = tmp_path / "two"
    shutil.copytree(synth_root, root)
    v = root / "v1.0-mini"
    t = {n: json.loads((v / f"{n}.json").read_text()) for n in ("sensor", "calibrated_sensor", "sample_data",
                                                                 "ego_pose")}
    top = next(s["token"] for s in t["sensor"] if s["channel"] == "LIDAR_TOP")
    t["sensor"].append({"token": "e" * 32, "channel": "LIDAR_FRONT", "modality": "lidar"})
    yaw = np.deg2rad(30.0)
    q = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    T_ego_front = pose_matrix_np([1.5, -0.4, 1.2], q)
    calib_top = {c["token"]: c for c in t["calibrated_sensor"] if c["sensor_token"] == top}
    t["calibrated_sensor"].append({"token": "d" * 32, "sensor_token": "e" * 32, "translation": [1.5, -0.4, 1.2],
                                   "rotation": q, "camera_intrinsic": []})
    added = []
    for i, sd in enumerate(x for x in t["sample_data"] if x["calibrated_sensor_token"] in calib_top and x["is_key_frame"]):
        c = calib_top[sd["calibrated_sensor_token"]]
        T_ego_top = pose_matrix_np(c["translation"], c["rotation"])
        pts = np.fromfile(root / sd["filename"], "<f4").reshape(-1, 5).copy()
        T = invert_rigid_np(T_ego_front) @ T_ego_top                    # TOP's frame -> FRONT's frame
        pts[:, :3] = (pts[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        name = f"samples/LIDAR_FRONT/front_{sd['token']}.pcd.bin"
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        pts.astype("<f4").tofile(root / name)
        pose = sd["ego_pose_token"]
        if i % 2 == 0:                                                  # its own record of the same pose
            own = dict(next(p for p in t["ego_pose"] if p["token"] == pose), token=f"{i:032x}")
            t["ego_pose"].append(own)
            pose = own["token"]
        added.append({**sd, "token": "c" + sd["token"][1:], "calibrated_sensor_token": "d" * 32, "filename": name,
                      "ego_pose_token": pose, "prev": "", "next": ""})
    t["sample_data"] += added
    for n, rows in t.items():
        (v / f"{n}.json").write_text(json.dumps(rows))
    return root, T_ego_front


def _keyframe_points(out) -> list[np.ndarray]:
    pts = []
    for sh in read_index(out).shards:
        with pa.memory_map(str(out / sh.files["keyframes"].file)) as f:
            t = pa.ipc.open_file(f).read_all()
        pts += [np.frombuffer(b, "<f4").reshape(-1, 5) for b in t.column("points").to_pylist()]
    return pts


def test_several_lidars_are_merged_in_the_first_ones_frame(synth_root, tmp_path):
    """LIDAR_FRONT sees LIDAR_TOP's points from elsewhere: merged into LIDAR_TOP's frame they are LIDAR_TOP's points
    again, after LIDAR_TOP's own (an analytic check of the calibration and pose chain), and the key frame keeps
    LIDAR_TOP's token and poses."""
    root, _ = _second_lidar(synth_root, tmp_path)
    run_prep(PrepOptions(dataroot=str(root), out=str(tmp_path / "top"), workers=1))            # LIDAR_TOP alone
    run_prep(PrepOptions(dataroot=str(root), out=str(tmp_path / "both"), workers=1, lidar="LIDAR_TOP,LIDAR_FRONT"))
    alone, both = _keyframe_points(tmp_path / "top"), _keyframe_points(tmp_path / "both")
    assert len(alone) == len(both) > 0
    for a, b in zip(alone, both):
        assert len(b) == 2 * len(a) > 0
        np.testing.assert_array_equal(b[:len(a)], a)
        np.testing.assert_allclose(b[len(a):, :3], a[:, :3], atol=2e-4)   # float32 round trip through FRONT's frame
        np.testing.assert_array_equal(b[len(a):, 3:], a[:, 3:])
    cols = ["lidar_token", "lidar_T_ego_lidar", "lidar_T_global_ego", "num_points"]
    for sa, sb in zip(read_index(tmp_path / "top").shards, read_index(tmp_path / "both").shards):
        ta, tb = (pa.ipc.open_file(str(o / s.files["keyframes"].file)).read_all().select(cols).to_pylist()
                  for o, s in ((tmp_path / "top", sa), (tmp_path / "both", sb)))
        for ra, rb in zip(ta, tb):
            assert rb["num_points"] == 2 * ra["num_points"] and {k: rb[k] for k in cols[:3]} == {k: ra[k] for k in cols[:3]}
    with pytest.raises(PrepError, match="--lidar LIDAR_X: not among the lidar sensors"):
        run_prep(PrepOptions(dataroot=str(root), out=str(tmp_path / "x"), workers=1, lidar="LIDAR_TOP,LIDAR_X"))
