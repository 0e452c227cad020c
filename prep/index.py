"""The shard format's one home for reading it: ``index.json`` (written last) from a local folder or any
pyarrow.fs URI, verification of a shard folder, and the scene names of a split (``resolve_split``) that
prep, the datasets and evaluation all use. The column schema is ``prep.schema``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.fs as pafs

from visionpad.io_utils import atomic_write_json, sha256_file
from visionpad.prep import object_store, schema
from visionpad.prep.errors import ShardError

INDEX_NAME = "index.json"
REJECTED_NAME = "rejected.jsonl"
OCC_MISSING_NAME = "occupancy_missing.jsonl"  # key frames without a labels.npz under --occ-root


def filesystem(source: Path | str):
    """(pyarrow filesystem, root path without a trailing slash, is it local) of a folder or a URI (s3://...)."""
    source = str(source)
    if source.startswith("s3://"):
        fs, path = object_store.s3_filesystem(source)
        return fs, path, False
    if "://" in source:
        try:
            fs, path = pafs.FileSystem.from_uri(source)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, OSError) as e:
            raise ShardError(f"{source}: not a usable filesystem URI ({str(e).splitlines()[0]})") from None
        return fs, path.rstrip("/"), isinstance(fs, pafs.LocalFileSystem)
    return pafs.LocalFileSystem(), source.rstrip("/"), True


def read_index(folder: Path | str) -> dict:
    """The parsed index.json of a shard folder or URI, checked for this toolkit's schema version."""
    fs, root, _ = filesystem(folder)
    p = f"{root}/{INDEX_NAME}"
    try:
        text = object_store.read_bytes(fs, p)
    except OSError as e:
        raise object_store.remote_error(p, e) from None
    if text is None:
        raise ShardError(f"{p}: no index.json (not a shard folder, or prep did not finish)")
    try:
        idx = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ShardError(f"{p}: not valid JSON ({e})") from e
    if not isinstance(idx, dict) or not isinstance(idx.get("shards"), list):
        raise ShardError(f"{p}: not a shard index (expected an object with a 'shards' list)")
    if idx.get("schema_version") != schema.SCHEMA_VERSION:
        raise ShardError(f"{p}: schema_version {idx.get('schema_version')!r}, this toolkit reads {schema.SCHEMA_VERSION!r}")
    return idx


def resolve_split(split: str | None, dataroot: str | None = None, version: str | None = None) -> set[str] | None:
    """Scene names of ``split``: a devkit split (train, val, mini_train, ...) or a name in the dataroot's own
    ``<version>/splits.json``; None for no split (every scene). ValueError naming both sources otherwise."""
    if split is None:
        return None
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes(verbose=False)
    if split in splits:
        return set(splits[split])
    custom = Path(dataroot) / version / "splits.json" if dataroot and version else None
    if custom is not None and custom.exists():
        data = json.loads(custom.read_text())
        if split in data:
            return set(data[split])
    raise ValueError(f"unknown split {split!r}: not a devkit split ({', '.join(sorted(splits))})"
                     + (f" nor in {custom}" if custom is not None else ""))


def _cache_path() -> Path:
    return Path(os.environ.get("VISIONPAD_CACHE", Path.home() / ".cache" / "visionpad")) / "verified.json"


_VERIFIED: dict = {}  # this process's verdicts: real path -> [size, mtime_ns, sha256]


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


_VERIFIED_NEW: set = set()  # verdicts not yet written to the cache file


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


def check_file(fs, path: str, record: dict, mode: str = "sha256", use_cache: bool = True) -> str | None:
    """The problem of one shard file against its index record (``mode`` none: exists; size: + byte count;
    sha256: + content hash), as one line, or None. Shared by ``shards verify`` and every reader.

    A local file's sha256 verdict is kept per machine (``$VISIONPAD_CACHE/verified.json``, default
    ``~/.cache/visionpad``) under its size and modification time, so each file is hashed once until it is
    rewritten, not by every process that opens it."""
    try:
        info = object_store.retry(f"stat {path}", lambda: fs.get_file_info(path))
    except OSError as e:
        raise object_store.remote_error(path, e) from None
    if info.type == pafs.FileType.NotFound:
        return f"{path}: missing (listed in index.json)"
    if mode == "none":
        return None
    if info.size != record["bytes"]:
        return f"{path}: {info.size} bytes, index.json says {record['bytes']}"
    if mode == "sha256":
        local = isinstance(fs, pafs.LocalFileSystem)
        key = os.path.realpath(path) if local else None
        if local and use_cache and _cached_verdicts().get(key) == [info.size, info.mtime_ns, record["sha256"]]:
            return None
        if local:
            digest = sha256_file(path)
        else:
            try:
                digest = object_store.remote_sha256(fs, path, info.size)
            except OSError as e:
                raise object_store.remote_error(path, e) from None
        if digest != record["sha256"]:
            return f"{path}: sha256 does not match index.json (file changed or corrupt)"
        if local:
            _remember(key, info.size, info.mtime_ns, record["sha256"])
    return None


def open_ipc_source(fs, path: str, size: int):
    """A random-access source for an Arrow IPC file: a memory map for a local file, and for a remote one a file
    whose reads are retried (``object_store.RetryingFile``)."""
    if isinstance(fs, pafs.LocalFileSystem):
        return pa.memory_map(path, "r")
    return pa.PythonFile(object_store.RetryingFile(fs, path, size), mode="r")


def verify(folder: Path | str, hashes: bool = True) -> list[str]:
    """Every problem of a shard folder (local or a URI) as one line each (empty list = healthy)."""
    try:
        idx = read_index(folder)
    except ShardError as e:
        return [str(e)]
    fs, root, _ = filesystem(folder)
    problems = []
    expected = {"cams": schema.CAM_SCHEMA, "keyframes": schema.KEYFRAME_SCHEMA}
    for sh in idx["shards"]:
        for kind, f in sh["files"].items():
            p = f"{root}/{f['file']}"
            problem = check_file(fs, p, f, "sha256" if hashes else "size", use_cache=False)  # always re-hash
            if problem:
                problems.append(problem)
                continue
            try:
                with open_ipc_source(fs, p, f["bytes"]) as src:
                    r = pa.ipc.open_file(src)
                    if not r.schema.equals(expected[kind], check_metadata=False):
                        problems.append(f"{p}: schema differs from {schema.SCHEMA_VERSION} {kind} schema")
                    elif r.schema.metadata.get(b"schema_version", b"").decode() != schema.SCHEMA_VERSION:
                        problems.append(f"{p}: schema_version metadata is not {schema.SCHEMA_VERSION}")
                    elif sum(r.get_batch(i).num_rows for i in range(r.num_record_batches)) != f["rows"]:
                        problems.append(f"{p}: row count differs from index.json ({f['rows']})")
            except pa.ArrowInvalid as e:
                problems.append(f"{p}: not a readable Arrow IPC file ({e})")
    save_verdicts()
    return problems
