"""The synthetic world is a faithful nuScenes dataroot: checked through the real devkit."""

import hashlib

import numpy as np
from tests.devkit_helpers import T_devkit as T

from visionpad.conventions import CAMERA_CHANNELS
from visionpad.synth import SynthOptions, generate
from visionpad.synth.gt import images_dir, occupancy_velocity_path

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
        gt = np.load(images_dir(synth_root) / f"{cam['token']}.npz")["depth"]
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
    occ = np.load(occupancy_velocity_path(synth_root, s['token']))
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


def test_cross_traffic_crosses_ahead_without_meeting_the_ego():
    from visionpad.synth import raycast, world

    T = 4.0
    for seed in range(5):
        plain = world.make_scene(np.random.default_rng(seed), T, seed=seed)
        sc = world.make_scene(np.random.default_rng(seed), T, seed=seed, cross_traffic=4)
        assert plain.speed == sc.speed and plain.yaw_rate == sc.yaw_rate  # same street, same ego
        ts = np.linspace(0.0, T, 41)
        ego = [sc.ego_pose(t) for t in ts]
        heading = np.array([[np.cos(y), np.sin(y)] for _, y in ego])
        v = sc.velocity[:, :2]
        speed = np.linalg.norm(v, axis=1)
        # velocity component across the ego's heading at the start (the road is nearly straight)
        across = np.abs(v @ np.array([-heading[0, 1], heading[0, 0]]))
        crossing = np.where((speed > 1.0) & (across > 0.9 * speed))[0]
        assert len(crossing) == 4
        assert not np.any((np.linalg.norm(plain.velocity[:, :2], axis=1) > 1.0)
                          & (np.abs(plain.velocity[:, :2] @ np.array([-heading[0, 1], heading[0, 0]]))
                             > 0.9 * np.linalg.norm(plain.velocity[:, :2], axis=1)))
        for m in crossing:
            # the box is oriented along its motion (length axis = motion direction)
            R = raycast.box_rotations(sc.yaw[m:m + 1])[0]
            assert abs(abs(R[:2, 0] @ v[m] / speed[m]) - 1.0) < 1e-6
            pos = np.array([sc.centers(t)[m, :2] for t in ts])       # [41, 2]
            ego_xy = np.array([e[0] for e in ego])
            rel = pos - ego_xy
            fwd = np.einsum("ti,ti->t", rel, heading)
            lat = np.einsum("ti,ti->t", rel, heading[:, ::-1] * [-1, 1])
            assert np.all(fwd > 3.0)                                     # always ahead of the ego's bumper
            assert np.any((np.abs(lat) < 20.0) & (fwd < 24.0))          # seen inside the cpu-tiny grid
        # no building or parked car stands in the side street: its centre line lies between the first
        # two crossing cars' lanes, along the road's heading there (the car's yaw minus 90 deg)
        road = sc.yaw[crossing[0]] - np.pi / 2
        along = np.array([np.cos(road), np.sin(road)])
        mid = (sc.center0[crossing[0], :2] + sc.center0[crossing[1], :2]) / 2
        for m in np.where((speed <= 1e-6) & np.isin(sc.kind, [world.KIND_BUILDING, world.KIND_VEHICLE]))[0]:
            d = abs((sc.center0[m, :2] - mid) @ along)
            half = sc.size_wlh[m, 1] / 2 if sc.kind[m] == world.KIND_BUILDING else 2.5  # parked: +-2.5 m kept free
            assert d + 0.5 >= world.CROSS_HALF_WIDTH_M + half


def test_cross_traffic_annotations_read_through_the_devkit(tmp_path):
    from nuscenes.nuscenes import NuScenes
    from pyquaternion import Quaternion

    generate(SynthOptions(out=str(tmp_path), scenes=1, seconds=2.0, width=32, height=18, seed=5, supersample=1,
                          cross_traffic=2))
    nusc = NuScenes("v1.0-mini", str(tmp_path), verbose=False)
    across = 0
    for ann in nusc.sample_annotation:
        v = nusc.box_velocity(ann["token"])[:2]
        if not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1.0:
            continue
        sample = nusc.get("sample", ann["sample_token"])
        ego = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        heading = Quaternion(ego["rotation"]).rotation_matrix[:2, 0]
        if abs(v @ heading) < 0.3 * np.linalg.norm(v):   # moving across the ego's heading
            across += 1
            yaw_dir = Quaternion(ann["rotation"]).rotation_matrix[:2, 0]
            assert abs(abs(yaw_dir @ v) / np.linalg.norm(v) - 1.0) < 1e-3  # the box points where it drives
    assert across >= 2


def test_all_classes_adds_objects_without_changing_the_street():
    from visionpad.synth import world

    for seed in range(3):
        base = world.make_scene(np.random.default_rng([seed, 0]), 4.0, seed=seed)
        full = world.make_scene(np.random.default_rng([seed, 0]), 4.0, seed=seed, all_classes=True)
        M = len(base.kind)
        np.testing.assert_array_equal(full.center0[:M], base.center0)
        np.testing.assert_array_equal(full.kind[:M], base.kind)
        new = np.arange(M, len(full.kind))
        assert len(new) > 5 and set(full.kind[new]) <= set(world.CLASS_WLH)
        rect = lambda m: world._rectangle(full.center0[m, :2], full.size_wlh[m], full.yaw[m])
        for m in new:  # a new object overlaps no other box where it is placed
            for o in range(len(full.kind)):
                assert o == m or not world.footprints_overlap(rect(m), rect(o)), (seed, m, o)


def test_footprint_overlap_is_the_separating_axis_test():
    from visionpad.synth.world import _rectangle, footprints_overlap

    a = _rectangle(np.zeros(2), (2.0, 4.0, 1.0), 0.0)           # x in [-2, 2], y in [-1, 1]
    assert footprints_overlap(a, _rectangle(np.array([3.9, 0.0]), (2.0, 4.0, 1.0), 0.0))
    assert not footprints_overlap(a, _rectangle(np.array([4.1, 0.0]), (2.0, 4.0, 1.0), 0.0))
    # a 2 m square centred at x = 3.2 reaches x = 2.2 axis-aligned, x = 3.2 - sqrt(2) = 1.79 rotated 45 deg
    b = lambda yaw: _rectangle(np.array([3.2, 0.0]), (2.0, 2.0, 1.0), yaw)
    assert not footprints_overlap(a, b(0.0)) and footprints_overlap(a, b(np.pi / 4))


def test_trainval_world_follows_the_devkit_split_and_has_the_detection_classes(det_nusc):
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.utils.splits import create_splits_scenes

    sp = create_splits_scenes(verbose=False)
    names = [s["name"] for s in det_nusc.scene]
    assert [n for n in names if n in sp["val"]] == ["scene-0103"] and all(n in sp["train"] for n in names[1:])
    seen = {category_to_detection_name(a["category_name"]) for a in det_nusc.sample_annotation}
    assert len(seen - {None}) >= 9, seen
    for a in det_nusc.sample_annotation:  # one attribute at most, of the right family (the devkit raises otherwise)
        attrs = [det_nusc.get("attribute", t)["name"] for t in a["attribute_tokens"]]
        assert len(attrs) <= 1
        fam = {"vehicle": "vehicle.", "human": "pedestrian.", "movable_object": None}[a["category_name"].split(".")[0]]
        if a["category_name"] in ("vehicle.bicycle", "vehicle.motorcycle"):
            fam = "cycle."
        assert (not attrs) if fam is None else attrs[0].startswith(fam), (a["category_name"], attrs)


def test_placeholder_world_has_the_rendered_worlds_tables(tmp_path):
    """--placeholder-images: the same 13 tables as the rendered world of the same options (annotations' point
    counts aside), every blob a hard link to one shared file, no ground truth; the devkit and prep read it."""
    import json
    import os

    from nuscenes.nuscenes import NuScenes

    from visionpad.prep import PrepOptions, run_prep
    from visionpad.synth import SynthOptions, generate
    from visionpad.synth.writer import PLACEHOLDER_DIR, PLACEHOLDER_LIDAR_PTS

    opts = dict(version="v1.0-trainval", scenes=3, seconds=1.0, width=32, height=18, seed=5, supersample=1,
                occ3d=False, val_fraction=0.34)
    rendered, ph = tmp_path / "rendered", tmp_path / "placeholder"
    generate(SynthOptions(out=str(rendered), **opts))
    generate(SynthOptions(out=str(ph), placeholder=True, **opts))
    tables = sorted(p.name for p in (rendered / "v1.0-trainval").glob("*.json"))
    assert len(tables) == 13 and tables == sorted(p.name for p in (ph / "v1.0-trainval").glob("*.json"))
    for name in tables:
        a, b = (json.loads((r / "v1.0-trainval" / name).read_text()) for r in (rendered, ph))
        if name == "sample_annotation.json":
            assert {x["num_lidar_pts"] for x in b} == {PLACEHOLDER_LIDAR_PTS}
            assert any(x["num_lidar_pts"] != PLACEHOLDER_LIDAR_PTS for x in a)
            a, b = ([{k: v for k, v in x.items() if k != "num_lidar_pts"} for x in t] for t in (a, b))
        assert a == b, name
    sd = json.loads((ph / "v1.0-trainval" / "sample_data.json").read_text())
    shared = {ext: os.stat(p).st_ino for ext, p in (
        (".jpg", ph / PLACEHOLDER_DIR / "camera_32x18.jpg"), (".pcd.bin", ph / PLACEHOLDER_DIR / "lidar.pcd.bin"))}
    for rec in sd:
        ext = ".jpg" if rec["filename"].endswith(".jpg") else ".pcd.bin"
        assert os.stat(ph / rec["filename"]).st_ino == shared[ext]
    assert not list((ph / "visionpad_gt" / "images").glob("*.npz"))
    assert len(NuScenes("v1.0-trainval", str(ph), verbose=False).sample_data) == len(sd)
    summary = run_prep(PrepOptions(dataroot=str(ph), version="v1.0-trainval", out=str(tmp_path / "shards")))
    assert summary["images"] == sum(r["fileformat"] == "jpg" for r in sd) and summary["rejected"] == 0


def test_a_trainval_sized_world_takes_the_devkit_splits_whole():
    from nuscenes.utils.splits import train, val

    from visionpad.synth.writer import scene_names

    names = scene_names(850, "v1.0-trainval", 0.25)
    assert len(set(names)) == 850
    assert set(names) == set(train) | set(val)
