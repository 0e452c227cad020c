"""Is a shard folder what its index says? One file at a time (:func:`check_file`, which every reader calls on
open) and the whole folder (:func:`verify`, ``visionpad shards verify``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.fs as pafs

from visionpad.io_utils import atomic_write_json, cache_root, sha256_file
from visionpad.shards import schema, store
from visionpad.shards.errors import ShardError
from visionpad.shards.index import FileRecord, read_index

TABLE_SCHEMAS = {"cams": schema.CAM_SCHEMA, "keyframes": schema.KEYFRAME_SCHEMA}
MODES = ("sha256", "size", "none")


def _cache_path() -> Path:
    return cache_root() / "verified.json"


_VERIFIED: dict = {}      # this process's verdicts: real path -> [size, mtime_ns, sha256]
_VERIFIED_NEW: set = set()  # verdicts not yet written to the cache file


def _cached_verdicts() -> dict:
    if not _VERIFIED:
        try:
            _VERIFIED.update(json.loads(_cache_path().read_text()))
        except (OSError, ValueError):
            pass
    return _VERIFIED


def _remember(key: str, size: int, mtime_ns: int, sha: str) -> None:
    _VERIFIED[key] = [size, mtime_ns, sha]
    _VERIFIED_NEW.add(key)


def save_verdicts() -> None:
    """Write this process's new verdicts to the per-machine cache once, after a batch of ``check_file`` calls
    (best effort: a read-only home only costs a re-hash in the next process)."""
    if not _VERIFIED_NEW:
        return
    try:
        p = _cache_path()
        p.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(p, _VERIFIED, indent=None)
        _VERIFIED_NEW.clear()
    except OSError:
        pass


def check_file(fs, path: str, record: FileRecord, mode: str = "sha256", use_cache: bool = True) -> str | None:
    """The problem of one shard file against its index record (``mode`` none: exists; size: + byte count;
    sha256: + content hash), as one line, or None. Shared by ``shards verify`` and every reader.

    A local file's sha256 verdict is kept per machine (``$VISIONPAD_CACHE/verified.json``, default
    ``~/.cache/visionpad``) under its size and modification time, so each file is hashed once until it is
    rewritten, not by every process that opens it."""
    try:
        info = store.retry(f"stat {path}", lambda: fs.get_file_info(path))
    except OSError as e:
        raise store.remote_error(path, e) from None
    if info.type == pafs.FileType.NotFound:
        return f"{path}: missing (listed in index.json)"
    if mode == "none":
        return None
    if info.size != record.bytes:
        return f"{path}: {info.size} bytes, index.json says {record.bytes}"
    if mode == "sha256":
        local = isinstance(fs, pafs.LocalFileSystem)
        key = os.path.realpath(path) if local else None
        if local and use_cache and _cached_verdicts().get(key) == [info.size, info.mtime_ns, record.sha256]:
            return None
        if local:
            digest = sha256_file(path)
        else:
            try:
                digest = store.remote_sha256(fs, path, info.size)
            except OSError as e:
                raise store.remote_error(path, e) from None
        if digest != record.sha256:
            return f"{path}: sha256 does not match index.json (file changed or corrupt)"
        if local:
            _remember(key, info.size, info.mtime_ns, record.sha256)
    return None


def check_table(reader: pa.ipc.RecordBatchFileReader, path: str) -> None:
    """ShardError unless an opened table carries this toolkit's schema version (every reader checks this)."""
    if reader.schema.metadata.get(b"schema_version", b"").decode() != schema.SCHEMA_VERSION:
        raise ShardError(f"shard file {path}: schema_version is not {schema.SCHEMA_VERSION}")


def verify(folder: Path | str, hashes: bool = True) -> list[str]:
    """Every problem of a shard folder (local or a URI) as one line each (empty list = healthy)."""
    try:
        idx = read_index(folder)
    except ShardError as e:
        return [str(e)]
    fs, root, _ = store.filesystem(folder)
    problems = []
    for _, table, f in idx.files():
        p = f"{root}/{f.file}"
        problem = check_file(fs, p, f, "sha256" if hashes else "size", use_cache=False)  # always re-hash
        if problem:
            problems.append(problem)
            continue
        try:
            with store.open_ipc_source(fs, p, f.bytes) as src:
                r = pa.ipc.open_file(src)
                if not r.schema.equals(TABLE_SCHEMAS[table], check_metadata=False):
                    problems.append(f"{p}: schema differs from {schema.SCHEMA_VERSION} {table} schema")
                elif r.schema.metadata.get(b"schema_version", b"").decode() != schema.SCHEMA_VERSION:
                    problems.append(f"{p}: schema_version metadata is not {schema.SCHEMA_VERSION}")
                elif sum(r.get_batch(i).num_rows for i in range(r.num_record_batches)) != f.rows:
                    problems.append(f"{p}: row count differs from index.json ({f.rows})")
        except pa.ArrowInvalid as e:
            problems.append(f"{p}: not a readable Arrow IPC file ({e})")
    save_verdicts()
    return problems
