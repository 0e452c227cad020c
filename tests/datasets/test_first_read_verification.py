"""First-read verification (the default for local folders): a dataset opens without hashing its shard files; each
file is hashed and validated when it is first read, by the process that reads it, before any sample of it is used;
a file that fails then is refused in one line, and no sample of it comes out; metadata read before the hash is
compared with the hashed bytes; ranks and workers of one machine share the verdicts."""

from __future__ import annotations

import json
import shutil
import struct

import numpy as np
import pytest

from visionpad.datasets import AdjacentFrameDataset
from visionpad.shards import verify as V
from visionpad.shards.errors import ShardError
from visionpad.shards.index import read_index


@pytest.fixture
def folder(shards, tmp_path, monkeypatch):
    monkeypatch.setenv("VISIONPAD_CACHE", str(tmp_path / "cache"))   # a fresh node: no verdicts, no metadata
    monkeypatch.setattr(V, "_VERIFIED", {})
    monkeypatch.setattr(V, "_VERIFIED_NEW", set())
    dst = tmp_path / "shards"
    shutil.copytree(shards, dst)
    return dst


@pytest.fixture
def hashed(monkeypatch):
    """The files this process hashed and validated, in order."""
    seen = []
    real = V._remember

    def remember(key, stamp, sha):
        seen.append(key)
        real(key, stamp, sha)

    monkeypatch.setattr(V, "_remember", remember)
    return seen


def scene_file(folder, scene_name, kind="cams"):
    sh = next(s for s in read_index(folder).shards if scene_name in s.scene_names)
    return folder / sh.files[kind].file


def test_opening_hashes_no_shard_file_and_a_read_hashes_only_its_shard(folder, hashed):
    ds = AdjacentFrameDataset(str(folder), shuffle=False, offsets=())
    meta_file = str((folder / "cams_meta.arrow").resolve())
    assert hashed == [meta_file]                                       # the metadata file only, before any sample
    first = next(iter(ds))
    mine = {str(scene_file(folder, first["scene_name"], k).resolve()) for k in ("cams", "keyframes")}
    assert set(hashed[1:]) <= mine and str(scene_file(folder, first["scene_name"]).resolve()) in hashed
    saved = json.loads(V._cache_path().read_text())                   # the verdict is the machine's at once
    assert set(hashed) <= set(saved)
    n = sum(1 for _ in AdjacentFrameDataset(str(folder), shuffle=False, offsets=()))
    assert n == ds.num_samples and len(set(hashed)) == len(hashed) <= 2 * len(read_index(folder).shards) + 1


def test_a_shard_corrupted_later_is_refused_at_its_first_read_and_none_of_its_samples_is_used(folder, hashed):
    ds = AdjacentFrameDataset(str(folder), shuffle=False, offsets=())
    order = list(dict.fromkeys(ds.scene_names))
    last = order[-1]
    victim = scene_file(folder, last)
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0x40                                       # inside the JPEG bytes: same size
    victim.write_bytes(bytes(data))
    seen = []
    with pytest.raises(ShardError, match=f"{victim.name}: sha256 does not match") as e:
        for s in ds:
            seen.append(s["scene_name"])
    assert "\n" not in str(e.value)
    assert seen and last not in seen                                   # the samples before it came out, none of it


@pytest.mark.parametrize("where", ["cams table", "metadata file"])
def test_metadata_read_before_the_hash_must_be_the_hashed_bytes(folder, where):
    """The metadata is read before the shard is hashed: from a cams table whose bytes are later put back (a folder
    without cams_meta.arrow), or from a metadata file that hashes right but disagrees with the cams table (a
    publisher's). Either way the metadata in use is not the hashed shard's own, so the shard is refused at its
    first read (and the cached metadata is dropped)."""
    ds0 = AdjacentFrameDataset(str(folder), shuffle=False, offsets=())
    victim = scene_file(folder, ds0.scene_names[-1])
    altered = victim
    if where == "cams table":
        idx = json.loads((folder / "index.json").read_text())
        del idx["cams_meta"]
        (folder / "index.json").write_text(json.dumps(idx))
    else:   # its first record batch is the first shard's: that shard's first image's fx
        altered, victim = folder / "cams_meta.arrow", folder / read_index(folder).shards[0].files["cams"].file
    good = altered.read_bytes()
    fx = float(ds0.src.meta.K[np.searchsorted(ds0.src.meta.shard, ds0.src.meta.shard.max())][0, 0])
    at = good.index(struct.pack("<d", fx))                             # the first image's fx in the K column
    shutil.rmtree(folder.parent / "cache" / "meta")                    # a fresh node again, metadata not yet built
    bad = good[:at] + struct.pack("<d", fx * 2) + good[at + 8:]
    altered.write_bytes(bad)
    if where == "metadata file":                                       # the index agrees with it
        import hashlib

        idx = json.loads((folder / "index.json").read_text())
        idx["cams_meta"]["sha256"] = hashlib.sha256(bad).hexdigest()
        (folder / "index.json").write_text(json.dumps(idx))
    ds = AdjacentFrameDataset(str(folder), shuffle=False, offsets=())  # metadata from the altered bytes
    if where == "cams table":
        victim.write_bytes(good)                                       # the right bytes back, before the first read
    assert (ds.src.meta.K[:, 0, 0] == fx * 2).sum() == 1                 # one image's fx, as altered
    with pytest.raises(ShardError, match=f"{victim.name}: its K differ from the metadata read when the dataset"):
        list(ds)
    assert not [p for p in (folder.parent / "cache" / "meta").glob("*-v1") if p.is_dir()]  # read again next time
    if where == "cams table":                                          # the folder is whole again
        assert sum(1 for _ in AdjacentFrameDataset(str(folder), shuffle=False, offsets=())) == ds.num_samples
    else:                                                              # the publisher's file is still wrong
        with pytest.raises(ShardError, match=f"{victim.name}: its K differ"):
            list(AdjacentFrameDataset(str(folder), shuffle=False, offsets=()))


def test_opening_with_verify_at_open_hashes_every_file_first(folder, hashed):
    AdjacentFrameDataset(str(folder), shuffle=False, offsets=(), verify_at="open")
    assert len(hashed) == len(read_index(folder).files())             # every shard file and the metadata file


READER = """
import json, sys
import visionpad.shards.verify as V
from visionpad.datasets import AdjacentFrameDataset
hashed = []
real = V._remember
V._remember = lambda key, stamp, sha: (hashed.append(key), real(key, stamp, sha))[1]
n = sum(1 for _ in AdjacentFrameDataset(sys.argv[1], shuffle=True, seed=int(sys.argv[2]), offsets=()))
print(json.dumps({"hashed": hashed, "samples": n}))
"""


def test_processes_reading_at_once_hash_each_file_once_on_the_machine(folder):
    import os
    import subprocess
    import sys

    env = {**os.environ, "VISIONPAD_CACHE": str(folder.parent / "cache")}
    procs = [subprocess.Popen([sys.executable, "-c", READER, str(folder), str(seed)], stdout=subprocess.PIPE, text=True,
                              env=env) for seed in (0, 1)]
    out = [json.loads(p.communicate(timeout=120)[0].strip().splitlines()[-1]) for p in procs]
    # samples without key-frame fields read only the cams tables (and, to open, the metadata file)
    files = [str((folder / f.file).resolve()) for _, kind, f in read_index(folder).files()
             if kind in ("cams", "cams_meta")]
    both = out[0]["hashed"] + out[1]["hashed"]
    assert sorted(both) == sorted(files)                  # every file read hashed once, by one of the two
    assert out[0]["samples"] == out[1]["samples"] > 0
