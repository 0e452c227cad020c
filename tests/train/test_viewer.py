"""``visionpad view`` writes Rerun recordings that Rerun's own reader (``rerun.chunk.RrdReader``) reads back as the
shard's data: every camera image of the scene at its timestamp with its JPEG bytes, its pinhole (K, size) and its pose
(T_global_ego @ T_ego_cam), the key frames' LiDAR points and boxes on the keyframe timeline, the map layers the key
frames carry; with a checkpoint the renders at render size, the rendered Gaussians and the velocity arrows, counted
against the model's own forward pass."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch

from visionpad.cli.main import main
from visionpad.config import make_config
from visionpad.shards.index import read_index
from visionpad.train import build
from visionpad.train.checkpoint import save_checkpoint

rerun = pytest.importorskip("rerun")  # the optional extra `view`; the test extra installs it
from rerun.chunk import RrdReader  # noqa: E402

TINY = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
        "vel_hidden=8", "gs_hidden=16"]


def read_back(path) -> dict:
    """entity -> component -> [(time µs or None, keyframe or None, value)] in the order of the time timeline."""
    out: dict = {}
    for ch in RrdReader(path).stream():
        b = ch.to_record_batch()
        names = b.schema.names
        t = b.column("time").cast(pa.int64()).to_pylist() if "time" in names else [None] * b.num_rows
        k = b.column("keyframe").to_pylist() if "keyframe" in names else [None] * b.num_rows
        for n in names:
            if ":" not in n:
                continue
            for ti, ki, v in zip(t, k, b.column(n).to_pylist()):
                if v is not None:
                    out.setdefault(ch.entity_path, {}).setdefault(n, []).append((ti // 1000 if ti else ti, ki, v))
    for comps in out.values():
        for rows in comps.values():
            rows.sort(key=lambda r: (r[0] or 0))
    return out


def scene_rows(shards, name):
    idx = read_index(shards)
    sh = next(s for s in idx.shards if name in s.scene_names)
    cams = pa.ipc.open_file(str(Path(shards) / sh.files["cams"].file)).read_all().to_pylist()
    kfs = pa.ipc.open_file(str(Path(shards) / sh.files["keyframes"].file)).read_all().to_pylist()
    return ([c for c in cams if c["scene_name"] == name],
            sorted((k for k in kfs if k["scene_name"] == name), key=lambda k: k["timestamp_us"]))


def rerun_mat3(flat) -> np.ndarray:
    return np.asarray(flat, np.float64).reshape(3, 3).T   # Rerun's 3x3 matrices are stored column-major


@pytest.fixture(scope="module")
def scene(shards):
    return read_index(shards).shards[0].scene_names[0]


def test_the_recording_holds_the_scenes_cameras_lidar_boxes_and_map(shards, scene, tmp_path):
    out = tmp_path / "v.rrd"
    assert main(["view", "--shards", str(shards), "--scene", scene, "--out", str(out)]) == 0
    got = read_back(out)
    cams, kfs = scene_rows(shards, scene)
    channels = sorted({c["channel"] for c in cams})
    for ch in channels:
        rows = sorted((c for c in cams if c["channel"] == ch), key=lambda c: c["timestamp_us"])
        img = got[f"/world/cameras/{ch}/image"]["EncodedImage:blob"]
        assert [r[0] for r in img] == [c["timestamp_us"] for c in rows]       # every image, key frames and sweeps
        assert bytes(img[-1][2][0]) == rows[-1]["jpeg"]                       # the stored bytes, not re-encoded
        keyed = {c["timestamp_us"]: c for c in rows}
        pose = got[f"/world/cameras/{ch}"]
        for (t, _, tr), (_, _, m) in zip(pose["Transform3D:translation"], pose["Transform3D:mat3x3"]):
            c = keyed[t]
            T = np.reshape(c["T_global_ego"], (4, 4)) @ np.reshape(c["T_ego_cam"], (4, 4))
            np.testing.assert_allclose(np.ravel(tr), T[:3, 3], rtol=0, atol=1e-3)
            np.testing.assert_allclose(rerun_mat3(m[0] if np.ndim(m) == 2 else m), T[:3, :3], atol=1e-6)
        for t, _, K in pose["Pinhole:image_from_camera"]:
            np.testing.assert_allclose(rerun_mat3(K[0] if np.ndim(K) == 2 else K), np.reshape(keyed[t]["K"], (3, 3)),
                                       atol=1e-4)
        w, h = pose["Pinhole:resolution"][0][2][0]
        assert (w, h) == (rows[0]["width"], rows[0]["height"])
        # key-frame images carry their key frame's index; sweeps are on the time timeline only
        kf_of = {k["sample_token"]: i for i, k in enumerate(kfs)}
        assert [r[1] for r in img] == [kf_of[c["sample_token"]] if c["is_key_frame"] else None for c in rows]
    lidar = got["/world/lidar"]["Points3D:positions"]
    assert [r[1] for r in lidar] == list(range(len(kfs)))
    for (_, i, pos), k in zip(lidar, kfs):
        pts = np.frombuffer(k["points"], "<f4").reshape(-1, 5)[:, :3]
        np.testing.assert_array_equal(np.asarray(pos, np.float32), pts)
    boxes = got["/world/boxes"]
    for (_, i, labels), (_, _, centres), k in zip(boxes["Boxes3D:labels"], boxes["Boxes3D:centers"], kfs):
        assert labels == [b["category"] for b in k["boxes"]]
        np.testing.assert_allclose(np.asarray(centres), [b["center"] for b in k["boxes"]], atol=1e-3)
    layers = {e["layer"] for k in kfs for e in k["map_elements"]}
    assert layers and {p.rsplit("/", 1)[1] for p in got if p.startswith("/world/map/")} == layers
    ego = got["/world/ego_trajectory"]["LineStrips3D:strips"][0][2][0]
    assert len(ego) == len(kfs)


def test_keyframes_only_and_a_list_of_samples(shards, scene, tmp_path):
    cams, kfs = scene_rows(shards, scene)
    n_ch = len({c["channel"] for c in cams})
    assert main(["view", "--shards", str(shards), "--scene", scene, "--keyframes-only", "--out", str(tmp_path / "k.rrd")]) == 0
    got = read_back(tmp_path / "k.rrd")
    n_img = sum(len(v["EncodedImage:blob"]) for p, v in got.items() if p.endswith("/image"))
    assert n_img == sum(c["is_key_frame"] for c in cams) and n_img <= len(kfs) * n_ch
    tok = kfs[1]["sample_token"]
    assert main(["view", "--shards", str(shards), "--scene", scene, "--samples", tok, "--out", str(tmp_path / "s.rrd")]) == 0
    got = read_back(tmp_path / "s.rrd")
    assert [r[1] for r in got["/world/lidar"]["Points3D:positions"]] == [1]
    assert {r[1] for p, v in got.items() if p.endswith("/image") for r in v["EncodedImage:blob"]} == {1}


def test_bad_input_is_one_line_and_a_link_at_out_is_replaced(shards, scene, tmp_path, capsys):
    assert main(["view", "--shards", str(shards), "--scene", "no-such-scene", "--out", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "no scene 'no-such-scene'" in err and scene in err and "\n" not in err
    assert not list(tmp_path.iterdir())                                      # nothing left behind
    assert main(["view", "--shards", str(shards), "--scene", scene, "--samples", "nope", "--out",
                 str(tmp_path / "x.rrd")]) == 2
    assert "no key frame 'nope'" in capsys.readouterr().err
    target = tmp_path / "elsewhere.txt"
    target.write_text("keep")
    os.symlink(target, tmp_path / "l.rrd")
    assert main(["view", "--shards", str(shards), "--scene", scene, "--keyframes-only", "--out", str(tmp_path / "l.rrd")]) == 0
    assert target.read_text() == "keep" and not (tmp_path / "l.rrd").is_symlink()
    assert main(["view", "--shards", str(shards), "--out", str(tmp_path / "x.txt")]) == 2
    assert "expected a file name ending in .rrd" in capsys.readouterr().err


@pytest.fixture(scope="module")
@torch.no_grad()
def ckpt(tmp_path_factory, shards, scene):
    """A tiny model whose velocity head predicts motion and whose decoder drops about half its Gaussians on the
    scene's first key frame (a fresh model predicts no motion and keeps every Gaussian)."""
    from visionpad.datasets import StreamingLoader

    cfg = make_config("cpu-tiny", TINY)
    torch.manual_seed(0)
    model = build.pretrain_model(cfg).eval()
    model.velocity_head.mlp[-1].weight.normal_(0, 1.0)
    last, n = model.decoder.mlp[-1], model.decoder.n_params
    last.weight.view(-1, n, last.weight.shape[1])[:, 10].normal_(0, 20.0)  # opacities that differ between voxels
    batch = next(iter(StreamingLoader(build.dataset(cfg, str(shards), "evaluate", scenes=[scene]))))
    opacity = model(batch, with_adjacent=False)["gaussians"]["opacities"][0]
    last.bias.view(-1, n)[:, 10] -= torch.atanh(opacity.median())    # opacity = tanh(raw): the median raw to 0
    p = tmp_path_factory.mktemp("viewck") / "m.pt"
    save_checkpoint(p, {"model": model.state_dict(), "config": cfg.to_dict()})
    return p


@torch.no_grad()
def test_with_a_checkpoint_the_renders_gaussians_and_velocity_are_the_models(shards, scene, ckpt, tmp_path,
                                                                             monkeypatch):
    from visionpad.datasets import StreamingLoader
    from visionpad.render import covered_depth
    from visionpad.train.tasks.pretrain.evaluation import MIN_COVERAGE_ALPHA, load_model
    from visionpad.train.viewer import model as viewer_model

    _, kfs = scene_rows(shards, scene)
    tok = kfs[0]["sample_token"]
    model, cfg = load_model(ckpt)
    ds = build.dataset(cfg, str(shards), "evaluate", scenes=[scene])
    batch = next(b for b in StreamingLoader(ds) if b["sample_token"][0] == tok)
    o = model(batch, with_adjacent=False)
    speed = model.velocity_head(o["volume"])[0].norm(dim=0)
    threshold = float(speed.median())          # the drawing threshold at the median: about half the voxels drawn
    monkeypatch.setattr(viewer_model, "MIN_SPEED_MPS", threshold)
    out = tmp_path / "m.rrd"
    assert main(["view", "--shards", str(shards), "--scene", scene, "--samples", tok, "--checkpoint", str(ckpt),
                 "--out", str(out)]) == 0
    got = read_back(out)
    W, H = cfg.render_size
    covered = 0
    for v, ch in enumerate(ds.channels):
        depth = got[f"/world/model/{ch}/depth"]
        fmt = depth["DepthImage:format"][0][2][0]
        assert (fmt["width"], fmt["height"]) == (W, H)
        d = np.frombuffer(bytes(depth["DepthImage:buffer"][0][2][0]), np.float32).reshape(H, W)
        np.testing.assert_array_equal(d, covered_depth(o["expected_depth"][0, v, 0], o["alpha"][0, v, 0],
                                                       MIN_COVERAGE_ALPHA).numpy())
        covered += int((d > 0).sum())
        rgb = np.frombuffer(bytes(got[f"/world/model/{ch}/rgb"]["Image:buffer"][0][2][0]), np.uint8).reshape(H, W, 3)
        ref = (o["color"][0, v].permute(1, 2, 0).clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()
        np.testing.assert_array_equal(rgb, ref)
    assert covered > 0
    keep = o["gaussians"]["opacities"][0] > 0
    pts = got["/world/model/gaussians"]["Points3D:positions"]
    assert [r[1] for r in pts] == [0] and 0 < int(keep.sum()) < keep.numel()
    np.testing.assert_allclose(np.asarray(pts[0][2], np.float32), o["gaussians"]["means"][0][keep].numpy(), atol=1e-6)
    alpha = np.asarray(got["/world/model/gaussians"]["Points3D:colors"][0][2], np.uint32) & 0xFF  # RGBA packed
    np.testing.assert_array_equal(alpha, np.round(o["gaussians"]["opacities"][0][keep].clamp(0, 1).numpy() * 255))
    vec = np.asarray(got["/world/model/velocity"]["Arrows3D:vectors"][0][2], np.float64).reshape(-1, 3)
    moving = int((speed >= threshold).sum())
    assert 0 < len(vec) == moving < speed.numel()
    np.testing.assert_allclose(np.sort(np.linalg.norm(vec, axis=1)),
                               np.sort(speed[speed >= threshold].numpy()) * viewer_model.ARROW_SECONDS, rtol=1e-5)
    assert np.all(vec[:, 2] == 0)
