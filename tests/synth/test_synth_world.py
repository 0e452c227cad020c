"""The synthetic world is a faithful nuScenes dataroot: checked through the real devkit."""

import hashlib

import numpy as np
from tests.devkit_helpers import T_devkit as T

from visionpad.conventions import CAMERA_CHANNELS
from visionpad.synth import SynthOptions, generate

TABLES = ["category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map"]


def test_devkit_loads_all_tables(nusc, synth_root):
    for t in TABLES:
        assert (synth_root / "v1.0-mini" / f"{t}.json").exists()
        assert len(getattr(nusc, t)) > 0, t
    assert len(nusc.ego_pose) == len(nusc.sample_data)  # one ego_pose per sample_data


def test_scene_names_from_official_mini_splits(nusc):
    from nuscenes.utils.splits import create_splits_scenes

    sp = create_splits_scenes()
    names = {s["name"] for s in nusc.scene}
    assert names <= set(sp["mini_train"]) | set(sp["mini_val"])
    assert set(sp["mini_val"]) <= names


def test_key_frames_one_per_camera_and_files_exist(nusc, synth_root):
    for s in nusc.sample:
        assert set(CAMERA_CHANNELS) | {"LIDAR_TOP"} == set(s["data"])
        for ch, tok in s["data"].items():
            path, boxes, K = nusc.get_sample_data(tok)
            assert (synth_root / nusc.get("sample_data", tok)["filename"]).exists()
            assert "/samples/" in path


def test_camera_timing_on_the_lidar_grid(nusc):
    """Camera gaps are 50 or 100 ms (150+ ms where a sweep was dropped), per-camera offsets differ."""
    gaps, dropped = [], 0
    for sc in nusc.scene:
        s0 = nusc.get("sample", sc["first_sample_token"])
        offsets = {}
        for ch in CAMERA_CHANNELS:
            sd = nusc.get("sample_data", s0["data"][ch])
            offsets[ch] = sd["timestamp"] - s0["timestamp"]
            while sd["next"]:
                nxt = nusc.get("sample_data", sd["next"])
                g = nxt["timestamp"] - sd["timestamp"]
                q = round(g / 50_000)
                assert abs(g - q * 50_000) <= 1000, g  # trigger jitter stays below 1 ms
                gaps.append(q)
                dropped += q > 2
                sd = nxt
        assert all(-45_000 <= o <= 0 for o in offsets.values())
        assert len(set(round(o / 1000) for o in offsets.values())) == 6
    assert {1, 2} <= set(gaps)
    assert dropped > 0  # drop_prob in the fixture makes dropped frames occur


def test_calibration_per_scene_and_sensor(nusc):
    assert len(nusc.calibrated_sensor) == len(nusc.scene) * 7
    for sc in nusc.scene:
        s0 = nusc.get("sample", sc["first_sample_token"])
        sd = nusc.get("sample_data", s0["data"]["CAM_BACK"])
        K = np.array(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])["camera_intrinsic"])
        K_front = np.array(nusc.get("calibrated_sensor", nusc.get("sample_data", s0["data"]["CAM_FRONT"])
                                    ["calibrated_sensor_token"])["camera_intrinsic"])
        assert K[0, 0] < 0.7 * K_front[0, 0]  # CAM_BACK is the wide one


def test_annotations_and_devkit_velocity(nusc, synth_root):
    moving = 0
    for ann in nusc.sample_annotation:
        assert len(ann["attribute_tokens"]) <= 1
        v = nusc.box_velocity(ann["token"])
        if ann["prev"] or ann["next"]:
            assert np.all(np.isfinite(v[:2]))
            moving += np.linalg.norm(v[:2]) > 1.0
    assert moving > 0
    inst = nusc.instance[0]
    a = nusc.get("sample_annotation", inst["first_annotation_token"])
    n = 1
    while a["next"]:
        a = nusc.get("sample_annotation", a["next"])
        n += 1
    assert n == inst["nbr_annotations"] and a["token"] == inst["last_annotation_token"]


def test_ground_truth_depth_agrees_with_lidar(nusc, synth_root):
    """Independent consistency: LIDAR_TOP points projected into a key-frame camera land on GT depth."""
    s = nusc.sample[2]
    lid = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
    pts = np.fromfile(synth_root / lid["filename"], dtype=np.float32).reshape(-1, 5)[:, :3].astype(np.float64)

    T_gl = T(nusc.get("ego_pose", lid["ego_pose_token"])) @ T(nusc.get("calibrated_sensor", lid["calibrated_sensor_token"]))
    checked = 0
    for ch in ("CAM_FRONT", "CAM_BACK"):
        cam = nusc.get("sample_data", s["data"][ch])
        cs = nusc.get("calibrated_sensor", cam["calibrated_sensor_token"])
        T_gc = T(nusc.get("ego_pose", cam["ego_pose_token"])) @ T(cs)
        p = (np.linalg.inv(T_gc) @ T_gl @ np.c_[pts, np.ones(len(pts))].T)[:3].T
        p = p[p[:, 2] > 1.0]
        uv = (np.array(cs["camera_intrinsic"]) @ p.T).T
        uv = uv[:, :2] / uv[:, 2:]
        gt = np.load(synth_root / "visionpad_gt" / "images" / f"{cam['token']}.npz")["depth"]
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = (u >= 0) & (u < cam["width"]) & (v >= 0) & (v < cam["height"])
        d_gt = gt[v[ok], u[ok]]
        good = d_gt > 0
        rel = np.abs(d_gt[good] - p[ok, 2][good]) / p[ok, 2][good]
        # cameras fire up to 43 ms before the lidar and pixels are discrete: the median must still agree
        assert np.median(rel) < 0.05
        checked += good.sum()
    assert checked > 50


def test_occupancy_ground_truth(nusc, synth_root):
    s = nusc.sample[0]
    occ = np.load(synth_root / "visionpad_gt" / "occupancy" / f"{s['token']}.npz")
    labels = occ["labels"]
    assert labels.shape == (32, 32, 6)
    assert (labels == 1).any() and (labels >= 2).any() and (labels == 0).any()


def test_deterministic_for_a_seed(tmp_path):
    def digest(root):
        h = hashlib.sha256()
        for p in sorted(root.rglob("*")):
            if p.is_file() and p.name != "README.json":
                h.update(p.relative_to(root).as_posix().encode())
                h.update(p.read_bytes())
        return h.hexdigest()

    kw = dict(scenes=1, seconds=1.0, width=32, height=18, seed=11, supersample=1)
    a = generate(SynthOptions(out=str(tmp_path / "a"), **kw))
    b = generate(SynthOptions(out=str(tmp_path / "b"), **kw))
    c = generate(SynthOptions(out=str(tmp_path / "c"), **{**kw, "seed": 12}))
    assert digest(a) == digest(b)
    assert digest(a) != digest(c)
