"""prep relies only on the nuScenes schema: a hand-written dataroot that our generator did not
make (two cameras, no LIDAR_TOP, pitched ego poses, different naming) converts correctly."""

import json

import cv2
import numpy as np
import pyarrow as pa
from pyquaternion import Quaternion

from visionpad.prep import PrepOptions, run_prep
from visionpad.shards.index import read_index
from visionpad.shards.verify import verify


def _write(root, version):
    rng = np.random.default_rng(0)
    t = lambda s: f"{s:0>32}"[-32:]
    (root / version).mkdir(parents=True)
    sensors = [{"token": t("s1"), "channel": "CAM_FRONT", "modality": "camera"},
               {"token": t("s2"), "channel": "CAM_BACK", "modality": "camera"}]
    K = [[50.0, 0, 19.5], [0, 50.0, 14.5], [0, 0, 1]]
    cs = [{"token": t(f"cs{i}"), "sensor_token": s["token"], "translation": [1.0 * i, 0.1, 1.5],
           "rotation": list(Quaternion(axis=[0.3, 0.2, 1], angle=0.7 + i).elements), "camera_intrinsic": K}
          for i, s in enumerate(sensors)]
    samples = [{"token": t(f"smp{i}"), "timestamp": 1_000_000 + 500_000 * i, "scene_token": t("scene"),
                "prev": t(f"smp{i-1}") if i else "", "next": t(f"smp{i+1}") if i < 2 else ""} for i in range(3)]
    sd, ep = [], []
    for ci, s in enumerate(sensors):
        ts_list = [1_000_000 + 100_000 * k - 7000 * ci for k in range(11)]
        toks = [t(f"sd{ci}_{k}") for k in range(11)]
        for k, ts in enumerate(ts_list):
            key = k % 5 == 0
            fn = f"{'samples' if key else 'sweeps'}/{s['channel']}/img_{ts}.jpg"
            (root / fn).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / fn), rng.integers(0, 255, (30, 40, 3), dtype=np.uint8))
            sd.append({"token": toks[k], "sample_token": samples[min(2, -(-k // 5))]["token"], "ego_pose_token": t(f"ep{ci}_{k}"),
                       "calibrated_sensor_token": cs[ci]["token"], "filename": fn, "fileformat": "jpg",
                       "width": 40, "height": 30, "timestamp": ts, "is_key_frame": key,
                       "prev": toks[k - 1] if k else "", "next": toks[k + 1] if k < 10 else ""})
            ep.append({"token": t(f"ep{ci}_{k}"), "timestamp": ts, "translation": [0.5 * k, 0.02 * k, 0.0],
                       "rotation": list(Quaternion(axis=[0.1, 1, 0.05], angle=0.01 * k).elements)})
    tables = {"category": [], "attribute": [], "visibility": [], "instance": [], "sensor": sensors,
              "calibrated_sensor": cs, "ego_pose": ep,
              "log": [{"token": t("log"), "logfile": "x", "vehicle": "x", "date_captured": "2020-01-01", "location": "x"}],
              "scene": [{"token": t("scene"), "name": "scene-0061", "description": "", "log_token": t("log"),
                         "nbr_samples": 3, "first_sample_token": samples[0]["token"], "last_sample_token": samples[-1]["token"]}],
              "sample": samples, "sample_data": sd, "sample_annotation": [],
              "map": [{"token": t("map"), "log_tokens": [t("log")], "category": "semantic_prior", "filename": "maps/m.png"}]}
    (root / "maps").mkdir()
    cv2.imwrite(str(root / "maps" / "m.png"), np.zeros((4, 4), np.uint8))
    for k, v in tables.items():
        (root / version / f"{k}.json").write_text(json.dumps(v, indent=2))


def test_foreign_dataroot(tmp_path):
    from nuscenes.nuscenes import NuScenes

    root = tmp_path / "foreign"
    _write(root, "v1.0-trainval")
    out = tmp_path / "s"
    summary = run_prep(PrepOptions(dataroot=str(root), version="v1.0-trainval", out=str(out)))
    assert summary["images"] == 22 and summary["keyframes"] == 3 and verify(out) == []
    nusc = NuScenes("v1.0-trainval", str(root), verbose=False)
    idx = read_index(out)
    with pa.memory_map(str(out / idx.shards[0].files["cams"].file), "r") as src:
        rows = pa.ipc.open_file(src).read_all().to_pylist()
    assert [r["channel"] for r in rows[:1]] == ["CAM_FRONT"]
    for r in rows:
        rec = nusc.get("ego_pose", nusc.get("sample_data", r["token"])["ego_pose_token"])
        M = np.eye(4)
        M[:3, :3] = Quaternion(rec["rotation"]).rotation_matrix
        M[:3, 3] = rec["translation"]
        np.testing.assert_allclose(np.reshape(r["T_global_ego"], (4, 4)), M, atol=1e-12)
    with pa.memory_map(str(out / idx.shards[0].files["keyframes"].file), "r") as src:
        kf = pa.ipc.open_file(src).read_all().to_pylist()
    assert all(k["lidar_token"] == "" and k["num_points"] == 0 for k in kf)
