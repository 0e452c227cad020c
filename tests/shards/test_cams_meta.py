"""cams_meta.arrow: the shards' per-image metadata in one file. Prep writes it from the cams tables (one record batch
per shard, listed in index.json with its size and sha256); a dataset builds the same metadata from it as from the
cams tables; a damaged or hostile one is refused in one line, at open or at the first read of the shard it
misdescribes."""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pyarrow as pa
import pytest

from tests.datasets import test_first_read_verification as first_read
from visionpad.datasets.meta import ARRAYS
from visionpad.shards import verify as V
from visionpad.shards.errors import ShardError
from visionpad.shards.index import read_index
from visionpad.shards.schema import CAMS_META_COLUMNS, CAMS_META_NAME


folder = first_read.folder   # a copy of the session's shards on a fresh node (no verdicts, no metadata)


def _table(path) -> pa.Table:
    with pa.memory_map(str(path)) as f:
        return pa.ipc.open_file(f).read_all()


def _batches(path) -> list:
    r = pa.ipc.open_file(pa.py_buffer(path.read_bytes()))   # in memory: the test rewrites the file after
    return [r.get_batch(i) for i in range(r.num_record_batches)]


def _source(folder):
    from visionpad.datasets.source import ShardSource

    return ShardSource(str(folder))


def test_prep_writes_every_shards_metadata_columns_in_index_order(folder):
    idx = read_index(folder)
    rec = idx.cams_meta
    path = folder / CAMS_META_NAME
    assert rec.file == CAMS_META_NAME and rec.bytes == path.stat().st_size
    assert rec.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    batches = _batches(path)
    assert len(batches) == len(idx.shards) and rec.rows == idx.num_images
    for sh, b in zip(idx.shards, batches):
        want = _table(folder / sh.files["cams"].file).select(list(CAMS_META_COLUMNS))
        assert pa.Table.from_batches([b]).equals(want.combine_chunks())   # the cams table's own columns, row for row
    assert V.verify(folder) == []


def test_the_metadata_from_the_file_equals_the_metadata_from_the_cams_tables(folder, tmp_path, monkeypatch):
    a = _source(folder)
    assert a.built_meta
    plain = tmp_path / "plain"
    shutil.copytree(folder, plain)
    idx = json.loads((plain / "index.json").read_text())
    del idx["cams_meta"]
    (plain / "index.json").write_text(json.dumps(idx))
    (plain / CAMS_META_NAME).unlink()
    monkeypatch.setenv("VISIONPAD_CACHE", str(tmp_path / "cache2"))
    b = _source(plain)
    assert b.built_meta and a.fingerprint == b.fingerprint   # the shard files name the data, not the derived file
    for k in ARRAYS:
        assert np.array_equal(getattr(a.meta, k), getattr(b.meta, k)), k


def _republish_meta(folder, data: bytes, rows: int | None = None) -> None:
    (folder / CAMS_META_NAME).write_bytes(data)
    idx = json.loads((folder / "index.json").read_text())
    idx["cams_meta"].update(bytes=len(data), sha256=hashlib.sha256(data).hexdigest())
    if rows is not None:
        idx["cams_meta"]["rows"] = rows
    (folder / "index.json").write_text(json.dumps(idx))


def _ipc(batches, schema) -> bytes:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_file(sink, schema) as w:
        for b in batches:
            w.write_batch(b)
    return sink.getvalue().to_pybytes()


def test_a_damaged_or_hostile_metadata_file_is_refused_in_one_line(folder):
    path = folder / CAMS_META_NAME
    good = path.read_bytes()
    batches = _batches(path)
    schema = batches[0].schema
    # a flipped byte: its hash no longer matches index.json
    bad = bytearray(good)
    bad[len(bad) // 2] ^= 0x01
    path.write_bytes(bytes(bad))
    with pytest.raises(ShardError, match=f"{CAMS_META_NAME}: sha256 does not match") as e:
        _source(folder)
    assert "\n" not in str(e.value)
    assert any(CAMS_META_NAME in p for p in V.verify(folder))
    # consistent with index.json, but one batch short of one per shard
    _republish_meta(folder, _ipc(batches[:-1], schema), sum(b.num_rows for b in batches[:-1]))
    with pytest.raises(ShardError, match="cams_meta.rows"):
        read_index(folder)
    _republish_meta(folder, _ipc([*batches[:-2], pa.concat_batches(batches[-2:])], schema), sum(b.num_rows for b in batches))
    with pytest.raises(ShardError, match=f"{CAMS_META_NAME}: {len(batches) - 1} record batches, expected one per shard"):
        _source(folder)
    # a token that is not a name: refused when the dataset opens, as in a cams table
    t = pa.Table.from_batches([batches[0]])
    i = t.schema.get_field_index("token")
    toks = t.column("token").to_pylist()
    toks[0] = "../escape"
    hostile = t.set_column(i, t.schema.field(i), pa.array(toks, pa.string())).to_batches()[0]
    _republish_meta(folder, _ipc([hostile, *batches[1:]], schema), sum(b.num_rows for b in batches))
    with pytest.raises(ShardError, match=r"column token: '../escape' is not a name"):
        _source(folder)
    # another file name in index.json is refused before anything is opened
    idx = json.loads((folder / "index.json").read_text())
    idx["cams_meta"]["file"] = "../cams_meta.arrow"
    (folder / "index.json").write_text(json.dumps(idx))
    with pytest.raises(ShardError, match="field cams_meta.file: expected cams_meta.arrow"):
        read_index(folder)


def test_prep_again_writes_the_same_file(det_root, tmp_path):
    from visionpad.prep import PrepOptions, run_prep

    out = tmp_path / "s"
    opts = PrepOptions(dataroot=str(det_root), version="v1.0-trainval", out=str(out), workers=1)
    run_prep(opts)
    first = (out / CAMS_META_NAME).read_bytes()
    run_prep(opts)                                   # resumes: every shard kept, the metadata file written again
    assert (out / CAMS_META_NAME).read_bytes() == first
    assert read_index(out).cams_meta.sha256 == hashlib.sha256(first).hexdigest()
