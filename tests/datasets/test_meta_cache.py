"""The per-machine metadata cache (datasets.meta): built once, memory-mapped by every process, equal to a direct
build; concurrent processes build it once; a damaged or unwritable cache never changes what a dataset reads."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest

from visionpad.datasets import meta as M
from visionpad.datasets.source import ShardSource
from visionpad.shards.index import read_index


def _direct(shards) -> M.CameraMeta:
    idx = read_index(shards)
    readers = [pa.ipc.open_file(pa.memory_map(str(shards / sh.files["cams"].file))) for sh in idx.shards]
    return M.build([r.read_all() for r in readers])


def _same(a: M.CameraMeta, b: M.CameraMeta):
    for name in M.ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert np.array_equal(x, y), name


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("VISIONPAD_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_cached_equals_direct_build_and_is_memory_mapped(shards, cache):
    first = ShardSource(str(shards))
    assert first.built_meta
    second = ShardSource(str(shards))
    assert not second.built_meta
    ref = _direct(shards)
    _same(first.meta, ref)
    _same(second.meta, ref)
    assert isinstance(second.meta.token, np.memmap) and not second.meta.token.flags.writeable
    assert second.meta.folder and str(cache) in second.meta.folder


def test_chain_links_match_a_token_lookup_loop(shards, cache):
    m = ShardSource(str(shards)).meta
    t = pa.concat_tables([pa.ipc.open_file(pa.memory_map(str(shards / sh.files["cams"].file))).read_all()
                          for sh in read_index(shards).shards])
    tokens, prev, nxt = (t.column(c).to_pylist() for c in ("token", "prev_token", "next_token"))
    for r in range(len(tokens)):  # brute force: search the whole token list
        want_prev = tokens.index(prev[r]) if prev[r] else -1
        want_next = tokens.index(nxt[r]) if nxt[r] else -1
        assert (m.prev_row[r], m.next_row[r]) == (want_prev, want_next)
    assert (m.prev_row >= 0).any() and (m.prev_row == -1).any()


def test_pickle_maps_the_files_again_instead_of_copying(shards, cache):
    ShardSource(str(shards))
    src = ShardSource(str(shards))
    blob = pickle.dumps(src.meta)
    assert len(blob) < 2000 < src.meta.token.nbytes  # the folder, not the arrays
    back = pickle.loads(blob)
    assert isinstance(back.T_global_ego, np.memmap)
    _same(back, src.meta)
    own = M.build([src.reader(i)[0].read_all() for i in range(len(src.shards))])  # no folder: pickled whole
    _same(pickle.loads(pickle.dumps(own)), own)


def test_damaged_cache_is_built_again(shards, cache):
    src = ShardSource(str(shards))
    folder = cache / "meta" / f"{src.fingerprint}-v{M.META_VERSION}"
    p = folder / "timestamp_us.npy"
    p.write_bytes(p.read_bytes()[:-40])  # truncated
    again = ShardSource(str(shards))
    assert again.built_meta
    _same(again.meta, _direct(shards))
    (folder / "token.npy").write_bytes(b"not an npy file")
    third = ShardSource(str(shards))
    assert third.built_meta
    _same(third.meta, _direct(shards))


def test_unwritable_cache_falls_back_to_an_own_copy(shards, tmp_path, monkeypatch, caplog):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    monkeypatch.setenv("VISIONPAD_CACHE", str(blocker))  # mkdir under a file fails
    src = ShardSource(str(shards))
    assert src.built_meta and src.meta.folder is None
    _same(src.meta, _direct(shards))
    assert "not writable" in caplog.text


RANK = """
import json, sys, time
from visionpad.datasets.adjacent import AdjacentFrameDataset
import visionpad.shards.verify as V
hashed = []
real = V.sha256_file
V.sha256_file = lambda p: (hashed.append(str(p)), real(p))[1]
ds = AdjacentFrameDataset(sys.argv[1], world_size=2, rank=int(sys.argv[2]), verify="sha256", verify_at=sys.argv[3])
print(json.dumps({"built": ds.src.built_meta, "hashed": len(hashed), "samples": ds.num_samples,
                  "first": [int(x) for x in ds.cur_rows[0]]}))
"""


@pytest.mark.parametrize("verify_at", ["open", "first-read"])
def test_ranks_started_together_build_and_hash_once(shards, tmp_path, verify_at):
    """Two ranks started together: one builds the metadata, the other maps it; opened with ``verify_at="open"`` one
    of them hashes every file and the other finds every verdict, with first-read neither hashes before its first
    sample."""
    env = {**os.environ, "VISIONPAD_CACHE": str(tmp_path / "fresh")}
    procs = [subprocess.Popen([sys.executable, "-c", RANK, str(shards), str(r), verify_at], stdout=subprocess.PIPE,
                              text=True, env=env) for r in range(2)]
    out = [json.loads(p.communicate(timeout=120)[0].strip().splitlines()[-1]) for p in procs]
    assert sorted(o["built"] for o in out) == [False, True]
    n_files = len(read_index(shards).files())
    assert sorted(o["hashed"] for o in out) == ([0, n_files] if verify_at == "open" else [0, 0])
    assert out[0]["samples"] == out[1]["samples"] and out[0]["first"] == out[1]["first"]
