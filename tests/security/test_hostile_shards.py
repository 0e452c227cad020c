"""Shards from someone else: a publisher who keeps index.json consistent with what it ships (sizes and hashes match)
and ships hostile content. Each is refused with one line naming the file and field, before it allocates what it
claims (peak memory of a fresh process against a clean run, with ``resource``)."""

import json
import os

import numpy as np
import pyarrow as pa
import pytest

from visionpad.datasets import AdjacentFrameDataset, StreamingLoader
from visionpad.shards.errors import ShardError
from visionpad.shards.verify import verify

from .hostile import (copy_shards, drop_cams_meta, ipc_bytes, peak_rss_mb, read_table, republish, rewrite,
                      ship_cams_meta, table_path, with_column)

MEMORY_SLACK_MB = 64   # documented bound: a refused hostile file costs at most this above a clean open


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    from visionpad.shards import verify as v

    monkeypatch.setenv("VISIONPAD_CACHE", str(tmp_path / "cache"))  # fresh verdicts and metadata
    monkeypatch.setattr(v, "_VERIFIED", {})
    monkeypatch.setattr(v, "_VERIFIED_NEW", set())
    return tmp_path / "cache"


@pytest.fixture
def hostile(shards, tmp_path, fresh_cache):
    return copy_shards(shards, tmp_path / "shards")


def refused(folder, match):
    with pytest.raises(ShardError, match=match) as e:   # when the dataset opens, or at the first read of the file
        list(AdjacentFrameDataset(str(folder), shuffle=False, offsets=()))
    assert "\n" not in str(e.value)
    return str(e.value)


OPEN = """
import os, sys
sys.path.insert(0, os.getcwd())
from visionpad.datasets import AdjacentFrameDataset
try:
    AdjacentFrameDataset({folder!r}, shuffle=False, offsets=())
    print("opened")
except Exception as e:
    print(type(e).__name__, str(e)[:200])
"""


def peak_of_open(folder, cache):
    env = {**os.environ, "VISIONPAD_CACHE": str(cache)}
    return peak_rss_mb(OPEN.format(folder=str(folder)), env)


def test_a_compressed_shard_is_refused_before_its_body_is_decompressed(shards, hostile, tmp_path, fresh_cache):
    t = read_table(hostile)
    bomb = t.slice(0, 1)
    bomb = with_column(bomb, "jpeg", [bytes(256 << 20)])  # 256 MB of zeros: a few hundred KB compressed
    data = ipc_bytes(bomb.replace_schema_metadata(t.schema.metadata), compression="zstd")
    assert len(data) < 2 << 20
    republish(hostile, 0, "cams", data, rows=1)
    ship_cams_meta(hostile)                       # with the publisher's cams_meta.arrow made from it
    from visionpad.datasets.source import ShardSource

    src = ShardSource(str(hostile))               # opens on cams_meta.arrow; no sample reads this one-row shard
    with pytest.raises(ShardError, match="compressed body"):
        src.reader(0)                             # its first read
    drop_cams_meta(hostile)                       # a folder without the metadata file: refused when it opens
    __import__("shutil").rmtree(fresh_cache / "meta")   # (on a machine that has not opened it before)
    msg = refused(hostile, "compressed body")
    assert str(table_path(hostile)) in msg
    assert any("compressed body" in p for p in verify(hostile))
    clean, said = peak_of_open(shards, tmp_path / "c1")
    bad, said_bad = peak_of_open(hostile, tmp_path / "c2")
    assert said == "opened" and said_bad.startswith("ShardError") and "compressed" in said_bad
    assert bad < clean + MEMORY_SLACK_MB, (bad, clean)


def test_string_offsets_past_their_buffer_are_refused_when_the_file_is_verified(hostile):
    t = read_table(hostile)
    tok = t.column("token").combine_chunks()
    offsets = np.frombuffer(tok.buffers()[1], np.int32, count=len(tok) + 1, offset=4 * tok.offset).copy()
    offsets[1] = 4_000_000  # far past the 32-byte token
    bad = pa.Array.from_buffers(pa.string(), len(tok), [None, pa.py_buffer(offsets.tobytes()), tok.buffers()[2]])
    i = t.schema.get_field_index("token")
    republish(hostile, 0, "cams", ipc_bytes(t.set_column(i, t.schema.field(i), bad)), t.num_rows)
    msg = refused(hostile, "not valid Arrow data")
    assert "record batch" in msg and str(table_path(hostile)) in msg
    assert any("not valid Arrow data" in p for p in verify(hostile))


@pytest.mark.parametrize("name", ["../x.cams.arrow", "/etc/passwd", "shard-00000.cams.arrow/../../x"])
def test_a_shard_file_name_that_is_not_the_writers_is_refused(hostile, name):
    idx = json.loads((hostile / "index.json").read_text())
    idx["shards"][0]["files"]["cams"]["file"] = name
    (hostile / "index.json").write_text(json.dumps(idx))
    refused(hostile, r"files\.cams\.file: expected shard-\d+\.cams\.arrow")
    assert "expected shard-" in verify(hostile)[0]


def test_a_shard_name_or_scene_name_that_could_be_a_path_is_refused(hostile):
    idx = json.loads((hostile / "index.json").read_text())
    idx["shards"][0]["scene_names"][0] = "../../tmp/evil"
    (hostile / "index.json").write_text(json.dumps(idx))
    refused(hostile, r"scene_names\[0\]: '\.\./\.\./tmp/evil' is not a name")


@pytest.mark.parametrize("column, value", [("token", "../../evil"), ("channel", "/tmp/CAM"), ("scene_name", "..")])
def test_names_in_the_tables_that_become_paths_are_refused_when_the_metadata_is_read(hostile, column, value):
    rewrite(hostile, lambda t: with_column(t, column, [value] * t.num_rows))
    refused(hostile, f"column {column}: {value!r} is not a name")


def _patch_sof(jpeg: bytes, w: int, h: int) -> bytes:
    b = bytearray(jpeg)
    i = 2
    while b[i + 1] not in (0xC0, 0xC1, 0xC2):
        i += 2 + ((b[i + 2] << 8) | b[i + 3])
    b[i + 5:i + 9] = bytes([h >> 8, h & 255, w >> 8, w & 255])
    return bytes(b)


def _first_sample(folder):  # by default a bad image skips its sample with one warning; here it raises
    ds = AdjacentFrameDataset(str(folder), shuffle=False, offsets=(), on_bad_image="raise")
    return next(iter(StreamingLoader(ds)))


def test_only_jpeg_bytes_are_decoded(hostile):
    import cv2

    png = cv2.imencode(".png", np.zeros((36, 64, 3), np.uint8))[1].tobytes()
    rewrite(hostile, lambda t: with_column(t, "jpeg", [png] * t.num_rows))
    from visionpad.datasets.frames import ImageDecodeError

    with pytest.raises(ImageDecodeError, match="not a JPEG") as e:
        _first_sample(hostile)
    assert "\n" not in str(e.value)


def test_a_jpeg_header_that_disagrees_with_the_table_is_refused(hostile):
    from visionpad.datasets.frames import ImageDecodeError

    rewrite(hostile, lambda t: with_column(t, "jpeg", [_patch_sof(j, 12000, 12000) for j in t.column("jpeg").to_pylist()]))
    with pytest.raises(ImageDecodeError, match="its JPEG header says 12000x12000, the table 64x36"):
        _first_sample(hostile)


DECODE = """
import os, sys
from visionpad.datasets import AdjacentFrameDataset, StreamingLoader
try:
    next(iter(StreamingLoader(AdjacentFrameDataset({folder!r}, shuffle=False, offsets=(), on_bad_image="raise"))))
    print("decoded")
except Exception as e:
    print(type(e).__name__, str(e)[:200])
"""


def test_a_huge_image_is_refused_before_it_is_decoded_even_when_the_table_agrees(shards, hostile, tmp_path):
    def huge(t):
        t = with_column(t, "jpeg", [_patch_sof(j, 30000, 30000) for j in t.column("jpeg").to_pylist()])
        return with_column(with_column(t, "width", [30000] * t.num_rows), "height", [30000] * t.num_rows)

    rewrite(hostile, huge)
    env = lambda c: {**os.environ, "VISIONPAD_CACHE": str(c)}  # noqa: E731
    clean, said = peak_rss_mb(DECODE.format(folder=str(shards)), env(tmp_path / "c1"))
    bad, said_bad = peak_rss_mb(DECODE.format(folder=str(hostile)), env(tmp_path / "c2"))
    assert said == "decoded", said
    assert said_bad.startswith("ImageDecodeError") and "at most 67108864 pixels" in said_bad, said_bad
    assert bad < clean + MEMORY_SLACK_MB, (bad, clean)


def test_a_verdict_is_not_reused_for_a_file_rewritten_with_the_same_size_and_mtime(shards, tmp_path, fresh_cache):
    import pyarrow.fs as pafs

    from visionpad.shards.index import read_index
    from visionpad.shards.verify import check_file

    folder = copy_shards(shards, tmp_path / "s")
    _, kind, rec = read_index(folder).files()[0]
    p = str(folder / rec.file)
    fs = pafs.LocalFileSystem()
    assert check_file(fs, p, rec, kind=kind) is None          # hashed, validated, remembered
    st = os.stat(p)
    with open(p, "r+b") as f:                                   # one byte changed in place ...
        f.seek(rec.bytes // 2)
        b = f.read(1)
        f.seek(rec.bytes // 2)
        f.write(bytes([b[0] ^ 0xFF]))
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))            # ... with its size and mtime as before
    assert "sha256 does not match" in check_file(fs, p, rec, kind=kind)


def test_malformed_headers_and_indexes_are_one_line_not_a_traceback(hostile, tmp_path):
    from visionpad.jpeg_header import jpeg_size
    from visionpad.shards.index import read_index
    from visionpad.shards.verify import check_table

    for data in (b"\xff\xd8\xff\xc0\x00\x05\x08\x00\x10\xff\xd9", b"\xff\xd8\xff\xc0\x00\x07\x08\xff\xd9"):
        with pytest.raises(ValueError, match="corrupt"):
            jpeg_size(data)
    (hostile / "index.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ShardError, match="nested too deeply"):
        read_index(hostile)
    t = pa.table({"a": [1]})
    p = tmp_path / "plain.arrow"
    p.write_bytes(ipc_bytes(t))
    with pa.memory_map(str(p)) as f:
        with pytest.raises(ShardError, match="schema_version is not"):
            check_table(pa.ipc.open_file(f), str(p), "cams")


def test_verdicts_someone_else_could_have_written_are_not_believed(shards, tmp_path, fresh_cache, monkeypatch):
    import pyarrow.fs as pafs

    from visionpad.shards import verify as v
    from visionpad.shards.index import read_index

    folder = copy_shards(shards, tmp_path / "s")
    _, kind, rec = read_index(folder).files()[0]
    p = str(folder / rec.file)
    assert v.check_file(pafs.LocalFileSystem(), p, rec, kind=kind) is None
    v.save_verdicts()
    verdicts = fresh_cache / "verified.json"
    assert os.path.realpath(p) in json.loads(verdicts.read_text())
    verdicts.chmod(0o666)                       # anyone could have written "this file is fine"
    monkeypatch.setattr(v, "_VERIFIED", {})
    hashed = []
    monkeypatch.setattr(v, "sha256_file", lambda path: hashed.append(path) or __import__(
        "visionpad.io_utils", fromlist=["sha256_file"]).sha256_file(path))
    assert v.check_file(pafs.LocalFileSystem(), p, rec, kind=kind) is None
    assert hashed == [p]                        # hashed again, not taken from the planted verdicts
