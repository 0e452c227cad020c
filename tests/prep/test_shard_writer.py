"""The streaming shard writer: arena growth, read-ahead and threaded hashing change no byte, the
recorded hash is the file's, and a file that vanishes after the preflight fails clearly."""

import hashlib

import pytest

import visionpad.prep.shard_writer as sw
import visionpad.prep.hashing_sink as st
from visionpad.prep import PrepError, PrepOptions, run_prep
from visionpad.shards.index import read_index


def _shard_bytes(folder):
    idx = read_index(folder)
    return {f.file: (folder / f.file).read_bytes() for sh in idx.shards for f in sh.files.values()}


def test_tiny_arenas_and_one_reader_give_identical_bytes(synth_root, shards, tmp_path, monkeypatch):
    # arenas far smaller than one image force the grow path on every batch; one read thread and a
    # data sync every 1000 bytes change the timing of every hand-over between the threads
    monkeypatch.setattr(st, "ARENA_INITIAL_BYTES", 100)
    monkeypatch.setattr(sw, "READ_THREADS", 1)
    monkeypatch.setattr(st, "SYNC_EVERY_BYTES", 1000)
    monkeypatch.setattr(sw, "_ARENAS", [])
    out = tmp_path / "s"
    run_prep(PrepOptions(dataroot=str(synth_root), out=str(out), shard_size_mb=0.001, workers=1))
    assert _shard_bytes(out) == _shard_bytes(shards)


def test_recorded_hash_and_size_are_the_files(shards):
    idx = read_index(shards)
    for sh in idx.shards:
        for f in sh.files.values():
            data = (shards / f.file).read_bytes()
            assert len(data) == f.bytes
            assert hashlib.sha256(data).hexdigest() == f.sha256


def test_file_vanishing_after_preflight_is_a_clear_error(synth_root, tmp_path, monkeypatch):
    import shutil

    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    victim = sorted((root / "sweeps" / "CAM_FRONT").glob("*.jpg"))[3]
    real = st.open_for_read

    def open_and_remove(path, *rule):
        if path == victim:
            victim.unlink()
        return real(path, *rule)

    monkeypatch.setattr(st, "open_for_read", open_and_remove)
    out = tmp_path / "s"
    with pytest.raises(PrepError, match=victim.name):
        run_prep(PrepOptions(dataroot=str(root), out=str(out), shard_size_mb=0.001, workers=1))
    assert not (out / "index.json").exists()
    assert not list(out.glob(".*.tmp.*")), "a failed shard leaves no temp file"
