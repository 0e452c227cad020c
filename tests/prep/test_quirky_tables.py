"""Tables as other rigs and extracts write them: links out of the tables, a missing first sample, missing records,
float / nanosecond / second timestamps, per-camera distortion, PNG images, a camera subset. Each gives its
documented outcome: a cut chain with one notice, a rounded value, or one line naming the record."""

from __future__ import annotations

import json
import logging
import shutil

import cv2
import numpy as np
import pyarrow as pa
import pytest

from visionpad.cli.main import main as cli_main
from visionpad.prep import PrepError, PrepOptions, run_prep
from visionpad.shards.index import read_index

VERSION = "v1.0-mini"


@pytest.fixture
def root(synth_root, tmp_path):
    """A copy of the session world whose tables a test edits (tables(name) / save(name, rows))."""
    dst = tmp_path / "root"
    shutil.copytree(synth_root, dst, ignore=shutil.ignore_patterns("visionpad_gt", "gts"))
    return dst


def tables(root, name):
    return json.loads((root / VERSION / f"{name}.json").read_text())


def save(root, name, rows):
    (root / VERSION / f"{name}.json").write_text(json.dumps(rows))


def cams(folder):
    idx = read_index(folder)
    rows = []
    for sh in idx.shards:
        with pa.memory_map(str(folder / sh.files["cams"].file), "r") as src:
            rows += pa.ipc.open_file(src).read_all().to_pylist()
    return rows


def prep(root, tmp_path, **kw):
    out = tmp_path / "shards"
    run_prep(PrepOptions(dataroot=str(root), out=str(out), **kw))
    return out


def _camera_sd(root, channel):
    sensor = {s["token"]: s["channel"] for s in tables(root, "sensor")}
    cs = {c["token"]: sensor[c["sensor_token"]] for c in tables(root, "calibrated_sensor")}
    return [sd for sd in tables(root, "sample_data") if cs[sd["calibrated_sensor_token"]] == channel]


def test_link_out_of_the_table_cuts_the_chain_once(root, tmp_path, caplog):
    sds = tables(root, "sample_data")
    front = sorted(_camera_sd(root, "CAM_FRONT"), key=lambda r: r["timestamp"])
    scene_of = {s["token"]: s["scene_token"] for s in tables(root, "sample")}
    first_scene = scene_of[front[0]["sample_token"]]
    in_scene = [r for r in front if scene_of[r["sample_token"]] == first_scene]
    cut = in_scene[3]  # a sweep or key frame in the middle of the scene: its next points outside the extract
    by_tok = {r["token"]: r for r in sds}
    by_tok[cut["token"]]["next"] = "f" * 32
    by_tok[in_scene[0]["token"]]["prev"] = "e" * 32   # and the first one's prev, as extracts at a scene start
    save(root, "sample_data", sds)
    with caplog.at_level(logging.WARNING, "visionpad.prep"):
        out = prep(root, tmp_path)
    notes = [r.getMessage() for r in caplog.records if "not in sample_data.json" in r.getMessage()]
    assert len(notes) == 2 and all("CAM_FRONT" in n for n in notes)
    rows = {r["token"]: r for r in cams(out)}
    assert rows[cut["token"]]["next_token"] == "" and rows[in_scene[0]["token"]]["prev_token"] == ""
    # the images after the cut are all there: a run starts again from the next key frame's image and walks back
    # to the cut, so only the link across it is gone
    assert rows[in_scene[4]["token"]]["prev_token"] == "" and rows[in_scene[4]["token"]]["next_token"]
    assert len(rows) == sum(1 for sd in sds if sd["fileformat"] == "jpg")


def test_missing_first_sample_and_annotation_links(root, tmp_path, caplog, nusc):
    scenes = tables(root, "scene")
    scenes[0]["first_sample_token"] = "d" * 32
    save(root, "scene", scenes)
    anns = tables(root, "sample_annotation")
    a = next(x for x in anns if x["prev"] and x["next"])
    a["prev"] = "c" * 32  # the devkit's own box_velocity raises KeyError on it
    save(root, "sample_annotation", anns)
    with caplog.at_level(logging.WARNING, "visionpad.prep"):
        out = prep(root, tmp_path)
    assert any("first_sample_token" in r.getMessage() for r in caplog.records)
    assert read_index(out).num_keyframes == len(nusc.sample)  # the scene's samples taken by time
    kf = {}
    for sh in read_index(out).shards:
        with pa.memory_map(str(out / sh.files["keyframes"].file), "r") as src:
            for row in pa.ipc.open_file(src).read_all().select(["boxes"]).to_pylist():
                kf.update({b["token"]: b for b in row["boxes"]})
    nxt = next(x for x in anns if x["token"] == a["next"])
    ts = {s["token"]: s["timestamp"] for s in tables(root, "sample")}
    want = (np.array(nxt["translation"]) - np.array(a["translation"])) / ((ts[nxt["sample_token"]] -
                                                                             ts[a["sample_token"]]) * 1e-6)
    np.testing.assert_allclose(kf[a["token"]]["velocity"], want, rtol=1e-9)


@pytest.mark.parametrize("field, expect", [
    # the devkit's own index follows this link on load: its KeyError is traced to the record
    ("calibrated_sensor_token", "sample_data [0-9a-f]+: its calibrated_sensor_token 0+ is not in calibrated_sensor.json"),
    ("ego_pose_token", "its ego_pose '0+' is not in ego_pose.json")])
def test_missing_record_is_one_line(root, tmp_path, capsys, field, expect):
    sds = tables(root, "sample_data")
    victim = _camera_sd(root, "CAM_BACK")[5]
    for sd in sds:
        if sd["token"] == victim["token"]:
            sd[field] = "0" * 32
    save(root, "sample_data", sds)
    assert cli_main(["prep", "--dataroot", str(root), "--out", str(tmp_path / "s")]) == 2
    err = [x for x in capsys.readouterr().err.splitlines() if x.startswith("error:")]
    assert len(err) == 1 and victim["token"] in err[0]
    assert __import__("re").search(expect, err[0])
    assert not (tmp_path / "s" / "index.json").exists()


@pytest.mark.parametrize("scale, unit", [(1000, "nanoseconds"), (1e-6, "seconds")])
def test_other_time_units_are_refused(root, tmp_path, scale, unit):
    for name in ("sample", "sample_data", "ego_pose"):
        rows = tables(root, name)
        for r in rows:
            r["timestamp"] = r["timestamp"] * scale
        save(root, name, rows)
    with pytest.raises(PrepError, match=rf"sample_data.json timestamp: the median gap .* look like {unit}"):
        prep(root, tmp_path)


def test_float_microseconds_are_rounded(root, tmp_path, nusc):
    for name in ("sample", "sample_data", "ego_pose"):
        rows = tables(root, name)
        for i, r in enumerate(rows):
            r["timestamp"] = r["timestamp"] + (0.2, 0.5, 0.7)[i % 3]
        save(root, name, rows)
    raw = {r["token"]: r["timestamp"] for r in tables(root, "sample_data")}
    rows = cams(prep(root, tmp_path))
    assert all(r["timestamp_us"] == round(raw[r["token"]]) for r in rows)  # nearest, ties to even (x.5)
    assert any(raw[r["token"]] % 1 == 0.5 for r in rows)


def test_camera_subset_and_unknown_camera(root, tmp_path):
    rows = cams(prep(root, tmp_path, cameras=("CAM_BACK", "CAM_FRONT")))
    assert {r["channel"] for r in rows} == {"CAM_FRONT", "CAM_BACK"}
    with pytest.raises(PrepError, match=r"--cameras: CAM_ZOOM not among the camera sensors of sensor.json "
                                        r"\(CAM_FRONT, CAM_FRONT_RIGHT"):
        prep(root, tmp_path, cameras=("CAM_ZOOM",))


DIST = [-0.2, 0.05, 0.001, -0.0005, 0.0]  # barrel: about 16 px at the corners of a 320 x 180 image


def _distort(img, K, dist):
    """The image a lens with ``dist`` would take of the pinhole image ``img``: each distorted pixel samples the
    pinhole image where cv2.undistortPoints sends it."""
    h, w = img.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = cv2.undistortPoints(np.stack([u.ravel(), v.ravel()], 1)[:, None], K, np.array(dist), P=K).reshape(h, w, 2)
    return cv2.remap(img, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR)


def test_distorted_camera_is_undistorted_at_prep(root, tmp_path):
    """One camera's images made as a lens with DIST takes them (at 5x the world's size, smooth: resampling a
    64 x 36 texture blurs more than the lens bends); prep's output matches the pinhole image, with the table's K."""
    from visionpad.geometry.camera import scale_K

    up = 5
    sensor = {s["channel"]: s["token"] for s in tables(root, "sensor")}
    cs = tables(root, "calibrated_sensor")
    Ks = {}
    for c in cs:
        if c["sensor_token"] == sensor["CAM_FRONT_LEFT"]:
            c["camera_distortion"] = DIST  # nuImages' field
            Ks[c["token"]] = scale_K(np.array(c["camera_intrinsic"]), up, up)
            c["camera_intrinsic"] = Ks[c["token"]].tolist()
    save(root, "calibrated_sensor", cs)
    sds = tables(root, "sample_data")
    pinhole = {}
    for sd in sds:
        if sd["calibrated_sensor_token"] not in Ks:
            continue
        p = root / sd["filename"]
        img = cv2.imread(str(p))
        img = cv2.resize(img, (img.shape[1] * up, img.shape[0] * up), interpolation=cv2.INTER_CUBIC)
        pinhole[sd["token"]] = img
        sd["width"], sd["height"] = img.shape[1], img.shape[0]
        cv2.imwrite(str(p), _distort(img, Ks[sd["calibrated_sensor_token"]], DIST), [cv2.IMWRITE_JPEG_QUALITY, 98])
    save(root, "sample_data", sds)
    rows = [r for r in cams(prep(root, tmp_path)) if r["channel"] == "CAM_FRONT_LEFT"]
    assert len(rows) == len(pinhole)
    errs, raw = [], []
    inner = (slice(30, -30), slice(40, -40))  # the border, where the pinhole view has no distorted source
    for r in rows:
        got = cv2.imdecode(np.frombuffer(r["jpeg"], np.uint8), cv2.IMREAD_COLOR).astype(float)
        ref = pinhole[r["token"]].astype(float)
        K = np.array(r["K"]).reshape(3, 3)
        np.testing.assert_allclose(K, Ks[r["calibrated_sensor_token"]])  # the matching K is the table's
        errs.append(np.abs(got - ref)[inner].mean())
        raw.append(np.abs(_distort(pinhole[r["token"]], K, DIST).astype(float) - ref)[inner].mean())
    assert np.mean(errs) < 0.3 * np.mean(raw), (np.mean(errs), np.mean(raw))


def test_unsupported_distortion_is_one_line(root, tmp_path):
    cs = tables(root, "calibrated_sensor")
    cs[0]["camera_distortion"] = [0.1, 0.2, 0.3]
    save(root, "calibrated_sensor", cs)
    with pytest.raises(PrepError, match=r"camera_distortion has 3 coefficients; expected 4, 5, 8"):
        prep(root, tmp_path)


def test_png_images_become_jpeg(root, tmp_path):
    sds = tables(root, "sample_data")
    back = {sd["token"] for sd in _camera_sd(root, "CAM_BACK")}
    originals = {}
    for sd in sds:
        if sd["token"] in back:
            img = cv2.imread(str(root / sd["filename"]))
            originals[sd["token"]] = img
            (root / sd["filename"]).unlink()
            sd["filename"] = sd["filename"].replace(".jpg", ".png")
            sd["fileformat"] = "png"
            cv2.imwrite(str(root / sd["filename"]), img)
    victim = sorted(back)[0]
    bad = next(sd for sd in sds if sd["token"] == victim)
    data = (root / bad["filename"]).read_bytes()
    (root / bad["filename"]).write_bytes(data[:len(data) // 2])  # truncated: no IEND
    save(root, "sample_data", sds)
    out = prep(root, tmp_path)
    rows = [r for r in cams(out) if r["channel"] == "CAM_BACK"]
    assert len(rows) == len(back) - 1
    for r in rows:
        assert r["jpeg"][:2] == b"\xff\xd8"
        got = cv2.imdecode(np.frombuffer(r["jpeg"], np.uint8), cv2.IMREAD_COLOR)
        assert got.shape == originals[r["token"]].shape
        assert np.abs(got.astype(float) - originals[r["token"]]).mean() < 2.0  # JPEG at quality 95
    rejected = [json.loads(x) for x in (out / "rejected.jsonl").read_text().splitlines()]
    assert [r["token"] for r in rejected] == [victim] and "IEND" in rejected[0]["reason"]
