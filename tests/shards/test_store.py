"""Shards on an S3-compatible store: a real HTTP server (moto's server mode) on 127.0.0.1 behind a fault-injecting
proxy, reached through pyarrow's own S3 client, as a cluster's object store would be."""

import hashlib
import json
import os
from pathlib import Path

import pyarrow.fs as pafs
import pytest
import torch

from tests.s3_server import make_bucket, s3_server
from visionpad.datasets import AdjacentFrameDataset
from visionpad.prep import PrepOptions, run_prep
from visionpad.prep.errors import PrepError
from visionpad.shards import store as object_store
from visionpad.shards.errors import ShardError
from visionpad.datasets import LidarPoints

pytest.importorskip("moto")
URI = "s3://vp-bucket/trainval/shards"


@pytest.fixture(scope="module")
def store():
    saved = {k: os.environ.get(k) for k in ("AWS_ENDPOINT_URL", "VISIONPAD_REMOTE_BACKOFF_S")}
    with s3_server() as (endpoint, proxy):
        os.environ["AWS_ENDPOINT_URL"] = endpoint  # how a user points pyarrow at an S3-compatible store
        os.environ["VISIONPAD_REMOTE_BACKOFF_S"] = "0.01"
        make_bucket(endpoint, "vp-bucket")
        yield proxy
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="module")
def published(store, synth_root, tmp_path_factory):
    """The test world prepared straight to the store (one scene per shard), with a connection reset and a 503
    injected into the upload of one shard."""
    store.clear()
    store.fail("PUT", "shard-00001.cams.arrow", "reset", 1)
    store.fail("POST", "shard-00002.keyframes.arrow", "503", 2)
    retries = object_store.STATS["retries"]
    staging = tmp_path_factory.mktemp("staging") / "s"
    summary = run_prep(PrepOptions(dataroot=str(synth_root), out=URI, shard_size_mb=0.001, staging=str(staging)))
    return {"summary": summary, "log": list(store.requests()), "retries": object_store.STATS["retries"] - retries,
            "staging": staging}


def _fs():
    return object_store.s3_filesystem(URI)


def _remote_sha(fs, path):
    with fs.open_input_stream(path) as f:
        return hashlib.sha256(f.read()).hexdigest()


def test_prep_to_s3_writes_each_object_whole_and_the_index_last(published, shards):
    fs, root = _fs()
    with fs.open_input_stream(f"{root}/index.json") as f:
        idx = json.loads(f.read())
    local = json.loads((Path(shards) / "index.json").read_text())
    assert len(idx["shards"]) == len(local["shards"]) > 2
    for sh, lsh in zip(idx["shards"], local["shards"]):
        for kind, rec in sh["files"].items():
            # the bytes on the store are the ones a local prep of the same world writes
            assert rec["sha256"] == lsh["files"][kind]["sha256"] == _remote_sha(fs, f"{root}/{rec['file']}")
    writes = [(m, p) for m, p, status in published["log"] if m in ("PUT", "POST") and status == 200]
    assert "index.json" in writes[-1][1], "index.json is not the last object written"
    assert not any("index.json" in p for _, p in writes[:-3]), "index.json uploaded before the shards"
    # one reset and two 503s reached the retry layer and were retried; the staging folder is gone
    assert published["retries"] >= 3
    assert any(s == 0 for _, p, s in published["log"] if "shard-00001.cams" in p)
    assert not published["staging"].exists()


def test_prep_to_s3_resumes_and_removes_objects_it_no_longer_lists(published, synth_root, store, tmp_path):
    again = run_prep(PrepOptions(dataroot=str(synth_root), out=URI, shard_size_mb=0.001, staging=str(tmp_path / "s")))
    n = published["summary"]["shards"]
    assert again["published"] == {"uploaded_shards": 0, "kept_shards": n, "removed_objects": 0}
    other = "s3://vp-bucket/other/shards"
    run_prep(PrepOptions(dataroot=str(synth_root), out=other, shard_size_mb=0.001, staging=str(tmp_path / "o")))
    one = run_prep(PrepOptions(dataroot=str(synth_root), out=other, shard_size_mb=512, staging=str(tmp_path / "p")))
    assert one["shards"] == 1 and one["published"]["removed_objects"] == 3 * (n - 1)
    fs, _ = _fs()
    names = sorted(i.base_name for i in fs.get_file_info(pafs.FileSelector("vp-bucket/other/shards")))
    assert [x for x in names if x.startswith("shard-")] == ["shard-00000.cams.arrow", "shard-00000.done.json",
                                                            "shard-00000.keyframes.arrow"]


def _same_samples(a, b):
    la, lb = list(a), list(b)
    assert len(la) == len(lb) > 0
    for sa, sb in zip(la, lb):
        assert sa["token"] == sb["token"]
        assert torch.equal(sa["images"], sb["images"]) and torch.equal(sa["T_global_ego"], sb["T_global_ego"])
        for k in sa["adjacent"]:
            assert torch.equal(sa["adjacent"][k]["images"], sb["adjacent"][k]["images"])


def test_dataset_over_s3_reads_what_a_local_folder_reads_through_transient_errors(published, shards, store):
    local = AdjacentFrameDataset(str(shards), shuffle=False, fields=(LidarPoints(),))
    store.clear()
    store.fail("GET", "shard-00000.cams.arrow", "503", 2)
    store.fail("GET", "shard-00001.cams.arrow", "reset", 1)
    retries = object_store.STATS["retries"]
    remote = AdjacentFrameDataset(URI, shuffle=False, fields=(LidarPoints(),), cache_dir="none")   # read in place
    assert object_store.STATS["retries"] - retries >= 2  # the 503s were retried and counted
    _same_samples(local, remote)
    # the reset happened; it was recovered (by the client's reconnect or by a counted retry) with the same bytes
    assert any(s == 0 for _, p, s in store.requests("GET", "shard-00001.cams"))
    assert torch.equal(next(iter(remote))["lidar_points"], next(iter(local))["lidar_points"])


def test_a_remote_folder_is_read_through_verified_local_copies_by_default(published, shards, store, tmp_path,
                                                                           monkeypatch):
    """Bytes on a store can change after they were hashed: by default they are read from local copies, downloaded
    once, hashed while written and re-checked on every open like local files."""
    monkeypatch.setenv("VISIONPAD_CACHE", str(tmp_path / "vc"))
    monkeypatch.delenv("VISIONPAD_SHARD_CACHE", raising=False)
    ds = AdjacentFrameDataset(URI, shuffle=False)
    assert not ds.src.reads_remotely
    assert sorted(p.name for p in (tmp_path / "vc" / "shards").iterdir()) == sorted(
        f"{f.sha256}.arrow" for _, _, f in ds.src.index.files())     # every shard file and the metadata file
    _same_samples(AdjacentFrameDataset(str(shards), shuffle=False), ds)
    assert AdjacentFrameDataset(URI, shuffle=False, cache_dir="none").src.reads_remotely


def test_shard_cache_downloads_each_file_once_across_epochs_and_processes(published, shards, store, tmp_path):
    cache = tmp_path / "cache"
    store.clear()
    first = AdjacentFrameDataset(URI, shuffle=False, cache_dir=str(cache))
    n_files = len(first.src.index.files())                             # every shard file and the metadata file
    gets = [p for m, p, _ in store.requests("GET") if ".arrow" in p]
    assert len({p.split("?")[0] for p in gets}) == n_files
    assert sorted(p.name for p in cache.iterdir()) == sorted(f"{f.sha256}.arrow" for _, _, f in first.src.index.files())
    store.clear()
    os.environ["VISIONPAD_SHARD_CACHE"] = str(cache)  # the variable every CLI reader honours
    try:
        second = AdjacentFrameDataset(URI, shuffle=False)
    finally:
        del os.environ["VISIONPAD_SHARD_CACHE"]
    for _ in range(2):  # two epochs
        list(second)
        second.set_epoch(second.epoch + 1)
    assert not [p for m, p, _ in store.requests("GET") if ".arrow" in p], "a cached shard was downloaded again"
    _same_samples(AdjacentFrameDataset(str(shards), shuffle=False), second)
    # a cached copy that was damaged is detected and downloaded again
    victim = next(cache.iterdir())
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    AdjacentFrameDataset(URI, shuffle=False, cache_dir=str(cache))
    assert hashlib.sha256(victim.read_bytes()).hexdigest() == victim.stem


def test_a_missing_or_changed_object_is_a_clear_error(published, store, tmp_path):
    fs, root = _fs()
    copy = "s3://vp-bucket/broken/shards"
    # a copy of the published folder with one object deleted and one overwritten
    for info in fs.get_file_info(pafs.FileSelector(root)):
        fs.copy_file(info.path, info.path.replace("trainval/shards", "broken/shards"))
    fs.delete_file("vp-bucket/broken/shards/shard-00001.cams.arrow")
    with pytest.raises(ShardError, match=r"shard-00001\.cams\.arrow: object not found \(listed in index.json\)"):
        AdjacentFrameDataset(copy, shuffle=False)          # the default: through local copies
    with pytest.raises(ShardError, match=r"shard-00001\.cams\.arrow: missing \(listed in index.json\)"):
        AdjacentFrameDataset(copy, shuffle=False, cache_dir="none")
    fs.copy_file(f"{root}/shard-00000.cams.arrow", "vp-bucket/broken/shards/shard-00001.cams.arrow")
    with pytest.raises(ShardError, match="shard-00001.cams.arrow"):
        AdjacentFrameDataset(copy, shuffle=False, cache_dir=str(tmp_path / "c"))
    with pytest.raises(ShardError, match="no index.json"):
        AdjacentFrameDataset("s3://vp-bucket/nothing/here", shuffle=False)
    with pytest.raises(PrepError, match="--out"):
        run_prep(PrepOptions(dataroot=".", out="nosuchscheme://x/y"))
    from visionpad.cli.main import main

    assert main(["shards", "verify", copy]) == 1
    assert main(["shards", "info", URI]) == 0


def test_worker_processes_stream_from_the_store(published, shards):
    from visionpad.datasets import StreamingLoader

    remote = StreamingLoader(AdjacentFrameDataset(URI, shuffle=False, cache_dir="none"), num_workers=2)
    local = AdjacentFrameDataset(str(shards), shuffle=False)
    assert [b["token"][0] for b in remote] == [s["token"] for s in local]
