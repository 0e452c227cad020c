"""AdjacentFrameDataset on real shards of the synthetic world, checked against the devkit."""

import json
import shutil

import numpy as np
import pytest
import torch
from tests.devkit_helpers import T_devkit as T

from visionpad.datasets import AdjacentFrameDataset, ResumeMismatch, StreamingLoader, collate
from visionpad.shards.errors import ShardError
from visionpad.datasets import Boxes, LidarPoints


def tokens(loader_or_ds, n=None):
    out = []
    for b in loader_or_ds:
        out.extend(b["sample_token"] if isinstance(b["sample_token"], list) else [b["sample_token"]])
        if n is not None and len(out) >= n:
            break
    return out




def test_sample_contract_and_devkit_adjacency(shards, nusc):
    ds = AdjacentFrameDataset(str(shards), shuffle=False, offsets=(-1, 1, 2))
    assert ds.num_samples > 0
    for s in ds:
        V = len(ds.channels)
        assert s["images"].shape[:2] == (V, 3) and s["images"].dtype == torch.float32
        assert 0 <= s["images"].min() and s["images"].max() <= 1
        assert s["K"].shape == (V, 3, 3) and s["T_global_ego"].dtype == torch.float64
        for o, a in s["adjacent"].items():
            for v in range(V):
                sd = nusc.get("sample_data", s["token"][v])
                walk = sd
                for _ in range(abs(o)):
                    walk = nusc.get("sample_data", walk["next"] if o > 0 else walk["prev"])
                assert a["token"][v] == walk["token"]
                assert a["dt_s"][v].item() == pytest.approx((walk["timestamp"] - sd["timestamp"]) / 1e6, abs=1e-6)
                Tc = T(nusc.get("ego_pose", sd["ego_pose_token"])) @ \
                    T(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]))
                Ta = T(nusc.get("ego_pose", walk["ego_pose_token"])) @ \
                    T(nusc.get("calibrated_sensor", walk["calibrated_sensor_token"]))
                np.testing.assert_allclose(a["T_camadj_cam"][v].numpy(), np.linalg.inv(Ta) @ Tc, atol=2e-5)
                Te = np.linalg.inv(T(nusc.get("ego_pose", walk["ego_pose_token"]))) @ \
                    T(nusc.get("ego_pose", sd["ego_pose_token"]))
                np.testing.assert_allclose(a["T_egoadj_ego"][v].numpy(), Te, atol=2e-5)
                scene = lambda t: nusc.get("sample", nusc.get("sample_data", t)["sample_token"])["scene_token"]
                assert scene(a["token"][v]) == scene(s["token"][v]) == s["scene"]


def test_missing_neighbours_skip_or_mask(shards):
    skip = AdjacentFrameDataset(str(shards), shuffle=False)
    mask = AdjacentFrameDataset(str(shards), shuffle=False, missing="mask")
    assert mask.num_samples > skip.num_samples
    invalid = 0
    for s in mask:
        for a in s["adjacent"].values():
            bad = ~a["valid"]
            invalid += int(bad.sum())
            assert (a["dt_s"][bad] == 0).all()
            assert torch.allclose(a["T_camadj_cam"][bad], torch.eye(4).expand(int(bad.sum()), 4, 4), atol=1e-6)
    assert invalid > 0
    # a tolerance below 50 ms leaves no valid pair at all: an error that says why
    with pytest.raises(ValueError, match=r"0 samples from 6 scene\(s\) \(no adjacent sweep at offsets \(-1, 1\) within 40000 us"):
        AdjacentFrameDataset(str(shards), shuffle=False, max_gap_us=40_000)


def test_same_order_at_0_and_2_workers(shards):
    runs = []
    for nw in (0, 2, 0):
        ds = AdjacentFrameDataset(str(shards), seed=5, batch_size=2)
        runs.append(tokens(StreamingLoader(ds, num_workers=nw)))
    assert runs[0] == runs[1] == runs[2] and len(runs[0]) == len(ds)
    ds.set_epoch(1)
    assert tokens(StreamingLoader(ds)) != runs[0]


@pytest.mark.parametrize("nw", [0, 2])
def test_exact_resume_many_points(shards, nw):
    def fresh():
        return AdjacentFrameDataset(str(shards), seed=1, batch_size=1, verify="size")

    full = []
    ld = StreamingLoader(fresh())
    for epoch in range(2):
        full += tokens(ld)
    n = len(full) // 2
    for cuts in ([1], [2, 3], [1, 2, 4], [n - 1, n + 1]):
        got, state, ds, pos = [], None, None, 0
        for cut in cuts + [2 * n]:
            ds = fresh()
            if state is not None:
                ds.load_state_dict(state)
            ld = StreamingLoader(ds, num_workers=nw)
            while pos < cut:
                it = iter(ld)
                for b in it:
                    got += b["sample_token"]
                    pos += 1
                    if pos >= cut:
                        break
                else:
                    continue
                break
            state = json.loads(json.dumps(ds.state_dict()))  # survives a checkpoint file
        assert got == full, cuts
        assert len(got) == len(set(zip(got, range(len(got)))))


def test_resume_refused_for_other_configuration(shards):
    ds = AdjacentFrameDataset(str(shards), seed=1, verify="none")
    state = ds.state_dict()
    for kw in ({"seed": 2}, {"subset": 0.5}, {"world_size": 2, "rank": 0}, {"batch_size": 4}):
        other = AdjacentFrameDataset(str(shards), **{"seed": 1, "verify": "none", **kw})
        with pytest.raises(ResumeMismatch, match="cannot resume"):
            other.load_state_dict(state)


def test_subset_by_scene_nested_and_splits_disjoint(shards):
    sets = [set(AdjacentFrameDataset(str(shards), subset=f, verify="none").scene_tokens) for f in (0.25, 0.5, 1.0)]
    assert sets[0] < sets[1] < sets[2]
    tr = AdjacentFrameDataset(str(shards), split="mini_train", verify="none")
    va = AdjacentFrameDataset(str(shards), split="mini_val", verify="none")
    assert not set(tr.scene_tokens) & set(va.scene_tokens)
    assert {s["scene"] for s in va} <= set(va.scene_tokens)


def test_equal_counts_across_ranks(shards):
    counts = []
    for r in range(3):
        ds = AdjacentFrameDataset(str(shards), world_size=3, rank=r, verify="none")
        counts.append(sum(1 for _ in ds))
    assert len(set(counts)) == 1 and counts[0] == len(ds)


def test_collate_adds_batch_dim(shards):
    ds = AdjacentFrameDataset(str(shards), shuffle=False, verify="none", fields=(LidarPoints(), Boxes()))
    it = iter(ds)
    b = collate([next(it), next(it)])
    assert b["images"].shape[0] == 2 and b["adjacent"][1]["T_camadj_cam"].shape[:2] == (2, len(ds.channels))
    assert len(b["lidar_points"]) == 2 and b["lidar_points"][0].shape[1] == 5 and len(b["token"]) == 2


def test_bad_input_errors(shards, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(shards, bad)
    f = sorted(bad.glob("*.cams.arrow"))[1]
    data = bytearray(f.read_bytes())
    data[-100] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(ShardError, match=f.name + ".*sha256"):
        AdjacentFrameDataset(str(bad), verify_at="open")
    with pytest.raises(ShardError, match=f.name):   # first-read: when it opens, or (metadata cached) when it is read
        list(AdjacentFrameDataset(str(bad), shuffle=False, offsets=()))
    f.unlink()
    with pytest.raises(ShardError, match=f.name + ".*missing"):
        AdjacentFrameDataset(str(bad))
    idx = json.loads((shards / "index.json").read_text())
    idx["schema_version"] = "visionpad-shards/0"
    other = tmp_path / "old"
    shutil.copytree(shards, other)
    (other / "index.json").write_text(json.dumps(idx))
    with pytest.raises(ShardError, match="schema_version"):
        AdjacentFrameDataset(str(other))
    with pytest.raises(ShardError, match="index.json"):
        AdjacentFrameDataset(str(tmp_path / "nothing"))


def test_undecodable_image_skip_or_raise(shards, monkeypatch):
    from visionpad.datasets import adjacent as mod

    ds = AdjacentFrameDataset(str(shards), shuffle=False, verify="none")
    n = len(ds)
    target = ds.cur_rows[1][0]
    src = ds.src

    def jpeg(shard, row, _orig=src.jpeg):
        buf = _orig(shard, row)
        if shard == src.meta.shard[target] and row == src.meta.row[target]:
            return np.zeros(10, np.uint8)
        return buf

    monkeypatch.setattr(src, "jpeg", jpeg)
    got = list(ds)
    assert len(got) == n and ds.bad_images == 1
    ds2 = AdjacentFrameDataset(str(shards), shuffle=False, verify="none", on_bad_image="raise")
    bad = (src.meta.shard[target], src.meta.row[target])
    monkeypatch.setattr(ds2.src, "jpeg", lambda s, r, _o=ds2.src.jpeg: np.zeros(10, np.uint8) if (s, r) == bad else _o(s, r))
    with pytest.raises(mod.ImageDecodeError, match="shard-"):
        list(ds2)


def test_remote_uri_through_pyarrow_fs(shards):
    a = AdjacentFrameDataset(str(shards), shuffle=False, verify="sha256")
    b = AdjacentFrameDataset("file://" + str(shards), shuffle=False, verify="sha256")
    sa, sb = next(iter(a)), next(iter(b))
    assert sa["token"] == sb["token"] and torch.equal(sa["images"], sb["images"])


def test_sweep_anchors(shards):
    kf = AdjacentFrameDataset(str(shards), shuffle=False, verify="none")
    sw = AdjacentFrameDataset(str(shards), shuffle=False, verify="none", anchor="sweeps")
    assert sw.num_samples > 2 * kf.num_samples
    s = next(iter(sw))
    ts = s["timestamp_us"].numpy()
    assert ts.max() - ts.min() <= 200_000  # the six views of one anchor are close in time


def test_reduced_jpeg_decode_matches_an_area_resize_and_scales_K(shards):
    import cv2

    from visionpad.geometry.camera import scale_K

    full = AdjacentFrameDataset(str(shards), offsets=(1,), shuffle=False, verify="none")
    small = AdjacentFrameDataset(str(shards), offsets=(1,), shuffle=False, verify="none", decode_min_size=(16, 9))
    exact = AdjacentFrameDataset(str(shards), offsets=(1,), shuffle=False, verify="none", decode_min_size=(17, 9))
    a, b, c = next(iter(full)), next(iter(small)), next(iter(exact))
    H, W = a["images"].shape[-2:]
    assert (W, H) == (64, 36) and b["images"].shape[-2:] == (9, 16)        # 1/4: ceil(64/4) x ceil(36/4) = 16 x 9
    assert c["images"].shape[-2:] == (18, 32)                                # 17 px wide needs 1/2
    for s, f in ((b, 4), (c, 2)):
        torch.testing.assert_close(s["K"].double(), scale_K(a["K"].double(), 1 / f, 1 / f))
        for key in ("K",):
            torch.testing.assert_close(s["adjacent"][1][key].double(), scale_K(a["adjacent"][1][key].double(), 1 / f, 1 / f))
        # the DCT-domain reduction is a pixel-area average: close to cv2's INTER_AREA resize of the full decode
        ref = np.stack([cv2.resize(np.ascontiguousarray(x.permute(1, 2, 0).numpy()), (W // f, H // f),
                                   interpolation=cv2.INTER_AREA) for x in a["images"]])
        diff = np.abs(s["images"].permute(0, 2, 3, 1).numpy() - ref)
        assert diff.mean() < 0.03, diff.mean()
    assert torch.equal(a["T_ego_cam"], b["T_ego_cam"]) and a["token"] == b["token"]


def test_readers_verify_content_when_opened_hashing_each_file_once(shards, tmp_path, monkeypatch):
    """With ``verify_at="open"`` every file is hashed when the source opens; a file's verdict is kept under its
    size and mtime, so a second reader does not hash again, and a rewritten file is hashed and caught."""
    import shutil

    import visionpad.shards.verify as index
    from visionpad.datasets.source import ShardSource
    from visionpad.shards.errors import ShardError
    from visionpad.shards.index import read_index

    folder = tmp_path / "s"
    shutil.copytree(shards, folder)
    calls = {"n": 0}
    real = index.sha256_file

    def counting(*a):
        calls["n"] += 1
        return real(*a)

    monkeypatch.setattr(index, "sha256_file", counting)  # the checker's hashes only
    ShardSource(str(folder), verify_at="open")
    first = calls["n"]
    assert first == len(read_index(folder).files())  # every shard file and the metadata file
    import json as _json

    saved = _json.loads(index._cache_path().read_text())   # written once for the batch, for the next process
    assert all(str(p.resolve()) in saved for p in folder.glob("*.arrow"))
    ShardSource(str(folder), verify_at="open")
    assert calls["n"] == first                       # cached: size + mtime unchanged
    victim = sorted(folder.glob("*.cams.arrow"))[0]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0x40
    victim.write_bytes(bytes(data))                  # same size, new mtime: hashed again, and refused
    with pytest.raises(ShardError, match=f"{victim.name}: sha256 does not match"):
        ShardSource(str(folder), verify_at="open")
    assert index.verify(folder)                      # `shards verify` always re-hashes


@pytest.mark.parametrize("kw, msg", [({"batch_size": 0}, "batch_size"), ({"max_gap_us": -1}, "max_gap_us"),
                                     ({"seed": -1}, "seed"), ({"offsets": (1.5,)}, "offsets"),
                                     ({"world_size": 2, "rank": 2}, "rank"), ({"world_size": 0, "rank": 0}, "world_size"),
                                     ({"max_gap_us": 0}, "0 samples")])
def test_dataset_arguments_are_checked_with_a_message(shards, kw, msg):
    with pytest.raises(ValueError, match=msg):
        AdjacentFrameDataset(str(shards), verify="none", **kw)


def test_a_loader_state_past_the_end_of_the_epoch_is_refused(shards):
    from visionpad.datasets.adjacent import ResumeMismatch

    ds = AdjacentFrameDataset(str(shards), verify="none")
    state = {**ds.state_dict(), "samples_consumed": len(ds) + 1}
    with pytest.raises(ResumeMismatch, match="consumed"):
        ds.load_state_dict(state)


def test_direct_iteration_is_counted_and_a_plain_worker_dataloader_refuses_state_dict(shards):
    from torch.utils.data import DataLoader

    from visionpad.datasets.collate import collate

    ds = AdjacentFrameDataset(str(shards), verify="none", seed=3)
    it = iter(ds)
    first = [next(it)["token"] for _ in range(3)]
    state = ds.state_dict()
    assert state["samples_consumed"] == 3
    again = AdjacentFrameDataset(str(shards), verify="none", seed=3)
    again.load_state_dict(state)
    rest_a = [s["token"] for s in it]
    rest_b = [s["token"] for s in again]
    assert rest_a == rest_b and len(first) + len(rest_a) == ds.num_samples  # resumed exactly where it stopped
    assert ds.epoch == 1 and ds.consumed == 0                             # a full pass starts the next epoch
    plain = AdjacentFrameDataset(str(shards), verify="none", seed=3)
    assert len(list(DataLoader(plain, batch_size=1, num_workers=2, collate_fn=collate))) == plain.num_samples
    with pytest.raises(RuntimeError, match="StreamingLoader"):
        plain.state_dict()
