"""The LiDAR channel of every key frame comes from the sensor table: LIDAR_TOP when there, else the only lidar
sensor (T4's LIDAR_CONCAT), a choice with --lidar when there are several; a dataset without one is said so at prep
and by the depth evaluation."""

import json
import logging
import shutil

import pyarrow as pa
import pytest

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
    with pytest.raises(PrepError, match="2 lidar sensors \\(LIDAR_CONCAT, LIDAR_FRONT\\).*--lidar"):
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
