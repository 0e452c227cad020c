"""prep carries the map expansion into the shards: vectors in the key frame's reference frame that, rasterised under
a BEV rotation and a mirror, are the world's map and the devkit's get_map_mask; a dataroot without the map is
listed, refused by the map task, fatal with --strict; a broken map file is one line."""

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest

from visionpad.map.canvas import Canvas
from visionpad.map.classes import STORED_LAYERS
from visionpad.map.raster import rasterize, transform_elements
from visionpad.datasets.augment import bev_matrix
from visionpad.datasets.fields import map_elements
from visionpad.prep import PrepOptions, run_prep
from visionpad.prep.errors import PrepError
from visionpad.shards.index import MAP_MISSING_NAME, read_index
from visionpad.synth import SynthOptions
from visionpad.synth import gt as synth_gt
from visionpad.synth.writer import scene_names, world_scene


def keyframe_rows(shards):
    idx = read_index(shards)
    rows = []
    for sh in idx.shards:
        rows += pa.ipc.open_file(str(Path(shards) / sh.files["keyframes"].file)).read_all().to_pylist()
    return rows


def world_options(root) -> SynthOptions:
    o = json.loads(synth_gt.readme_path(root).read_text())["options"]
    return SynthOptions(**{k: tuple(v) if isinstance(v, list) else v for k, v in o.items()})


def layout_of(root, scene_name):
    opt = world_options(root)
    idx = scene_names(opt.scenes, opt.version, opt.val_fraction).index(scene_name)
    return world_scene(opt, idx)[0].layout


def test_every_key_frame_carries_its_map_in_the_reference_frame(shards, nusc):
    idx = read_index(shards)
    assert idx.map is not None and idx.map.labelled_keyframes == idx.num_keyframes and idx.map.missing_keyframes == 0
    assert set(idx.map.locations) == {nusc.get("log", s["log_token"])["location"] for s in nusc.scene}
    assert (Path(shards) / MAP_MISSING_NAME).read_text() == ""
    for row in keyframe_rows(shards):
        sample = nusc.get("sample", row["sample_token"])
        ego = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["CAM_FRONT"])["ego_pose_token"])
        T = np.asarray(row["map_T_global_ref"]).reshape(4, 4)
        assert np.allclose(T[:2, 3], ego["translation"][:2]) and T[2, 3] == 0.0  # planar: x, y, yaw
        assert row["map_location"] == nusc.get("log", nusc.get("scene", sample["scene_token"])["log_token"])["location"]
        layers = {e["layer"] for e in row["map_elements"]}
        assert {"drivable_area", "lane", "walkway", "lane_divider", "road_divider", "contour"} <= layers <= set(STORED_LAYERS)
        for e in row["map_elements"]:   # inside the stored patch
            pts = np.asarray(e["rings"][0], np.float32).reshape(-1, 2)
            assert np.all(np.abs(pts) <= idx.map.patch_half_m + 1e-3)


def _frame_with_side_street(root, shards):
    for row in keyframe_rows(shards):
        lay = layout_of(root, row["scene_name"])
        if lay.cross_s is not None and any(e["layer"] == "stop_line" for e in row["map_elements"]):
            return row, lay
    pytest.skip("no key frame near a side street in this world")


def _band(mask):
    """Cells within 1.5 cells of the mask's edge (the devkit rounds vertices and fills every touched pixel)."""
    k = np.ones((5, 5), np.uint8)
    return cv2.dilate(mask, k).astype(bool) & ~cv2.erode(mask, k).astype(bool)


def test_stored_vectors_rotated_and_mirrored_are_the_map(synth_root, shards):
    from nuscenes.map_expansion.map_api import NuScenesMap

    row, lay = _frame_with_side_street(synth_root, shards)
    stored = map_elements(row["map_elements"])
    T_global_ref = np.asarray(row["map_T_global_ref"]).reshape(4, 4)
    theta, res, half = np.deg2rad(25.0), 0.1, 30.0
    canvas = Canvas(-half, half, -half, half, res)
    devkit = NuScenesMap(str(synth_root), row["map_location"])
    yaw_ref = np.arctan2(T_global_ref[1, 0], T_global_ref[0, 0])
    polygons = ("drivable_area", "road_segment", "lane", "ped_crossing", "walkway", "stop_line")
    for flip_y in (False, True):
        A = bev_matrix(theta, 1.0, flip_y=flip_y)
        ours = {l: rasterize(transform_elements(stored, A), canvas, (l,), 2) for l in polygons}
        # (a) the world's exact map at every cell centre of the rotated/mirrored frame
        c = canvas.centres().reshape(-1, 2)
        p_ref = np.concatenate([c, np.zeros((len(c), 1)), np.ones((len(c), 1))], 1) @ np.linalg.inv(A).T
        xy = (p_ref @ T_global_ref.T)[:, :2].reshape(*canvas.dims, 2)
        for l in polygons:
            exact = lay.layer_mask(l, xy)
            iou = (exact & ours[l].astype(bool)).sum() / max((exact | ours[l].astype(bool)).sum(), 1)
            assert exact.sum() > 100 and iou >= 0.99, (l, flip_y, iou)
        # (b) the devkit's get_map_mask of the rotated patch (mirrored: its flip along y); its pixel centres sit on
        # integer canvas coordinates, so the patch is moved by half a cell to put them on our cell centres
        centre = T_global_ref @ np.linalg.inv(bev_matrix(theta, 1.0)) @ np.array([res / 2, res / 2, 0.0, 1.0])
        n = canvas.dims[0]
        dk = devkit.get_map_mask((centre[0], centre[1], 2 * half, 2 * half), np.degrees(yaw_ref - theta), list(polygons),
                                 (n, n))
        dk = dk.transpose(0, 2, 1)                          # [C, rows = y, cols = x] -> [C, x, y]
        if flip_y:
            dk = dk[:, :, ::-1]
        for k, l in enumerate(polygons):
            o, d = ours[l].astype(bool), dk[k].astype(bool)
            assert not ((o != d) & ~_band(ours[l])).any(), (l, flip_y)
            if l in ("drivable_area", "road_segment"):
                assert (o & d).sum() / (o | d).sum() >= 0.99, (l, flip_y)
        # a transposed (or un-mirrored) read of the same vectors would not pass
        wrong = ours["drivable_area"].T if not flip_y else ours["drivable_area"][:, ::-1]
        d = dk[0].astype(bool)
        assert (wrong.astype(bool) != d).sum() > 20 * _band(ours["drivable_area"]).sum() / 10


@pytest.fixture(scope="module")
def no_map_root(synth_root, tmp_path_factory):
    """The session world without maps/expansion (everything else linked)."""
    root = tmp_path_factory.mktemp("nomap")
    for p in synth_root.iterdir():
        if p.name != "maps":
            os.symlink(p, root / p.name)
    (root / "maps").mkdir()
    for p in (synth_root / "maps").glob("*.png"):
        os.symlink(p, root / "maps" / p.name)
    return root


def test_a_dataroot_without_the_map_is_listed_and_the_map_task_refuses(no_map_root, tmp_path, capsys):
    out = tmp_path / "shards"
    s = run_prep(PrepOptions(dataroot=str(no_map_root), out=str(out), follow_links=True))
    idx = read_index(out)
    assert s["map_missing"] == idx.num_keyframes and s["map_keyframes"] == 0
    listed = [json.loads(l) for l in (out / MAP_MISSING_NAME).read_text().splitlines()]
    assert len(listed) == idx.num_keyframes and all(l["expected"].endswith(".json") for l in listed)
    assert idx.map.missing and all("maps/expansion/" in f for f in idx.map.missing)
    assert all(r["map_location"] == "" and r["map_elements"] == [] for r in keyframe_rows(out))
    from visionpad.cli.main import main

    rc = main(["finetune", "--task", "map", "--shards", str(out), "--init", "scratch", "--out", str(tmp_path / "r"),
               "train_split=all", "--max-steps", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("error: ") and "maps/expansion/" in err[-1] and "no key frame" in err[-1]
    with pytest.raises(PrepError, match=r"--strict: \d+ key frame\(s\) have no map expansion \(missing .*maps/expansion/"):
        run_prep(PrepOptions(dataroot=str(no_map_root), out=str(tmp_path / "strict"), strict=True, follow_links=True))


def test_a_broken_map_file_is_one_line(synth_root, tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    for p in synth_root.iterdir():
        if p.name != "maps":
            os.symlink(p, root / p.name)
    shutil.copytree(synth_root / "maps", root / "maps")
    bad = sorted((root / "maps" / "expansion").glob("*.json"))[0]
    bad.write_text('{"version": "1.3", "canvas_edge": [10, 10], "polygon": [')
    with pytest.raises(PrepError) as e:
        run_prep(PrepOptions(dataroot=str(root), out=str(tmp_path / "s"), follow_links=True))
    assert str(bad) in str(e.value) and "\n" not in str(e.value)


def test_shards_of_the_previous_format_are_refused_naming_the_version(shards, tmp_path):
    from visionpad.shards.errors import ShardError

    old = tmp_path / "old"
    old.mkdir()
    idx = json.loads((Path(shards) / "index.json").read_text())
    idx["schema_version"] = "visionpad-shards/2"
    (old / "index.json").write_text(json.dumps(idx))
    with pytest.raises(ShardError, match=r"schema_version 'visionpad-shards/2', this toolkit reads 'visionpad-shards/3' "
                                         r"\(run visionpad prep again"):
        read_index(old)
