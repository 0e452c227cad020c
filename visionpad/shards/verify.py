"""Is a shard folder what its index says? One file at a time (:func:`check_file`, which every reader calls on
open) and the whole folder (:func:`verify`, ``visionpad shards verify``).

Files from someone else are checked before anything is allocated from them: the table's schema and version and the
absence of compressed bodies on every open (:func:`check_table`), and, once per file when it is hashed, every
record batch's buffers and offsets in full (:func:`validate_table`), so that no later read can run past a buffer."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.fs as pafs

from visionpad.io_utils import (UnsafeCache, atomic_write_json, cache_root, check_private, open_lock, private_dir,
                                sha256_file)
from visionpad.shards import schema, store
from visionpad.shards.errors import ShardError
from visionpad.shards.index import FileRecord, read_index
from visionpad.shards.ipc_body import MalformedIPC, batch_blocks, compressed_batches

TABLE_SCHEMAS = {"cams": schema.CAM_SCHEMA, "keyframes": schema.KEYFRAME_SCHEMA, "cams_meta": schema.CAMS_META_SCHEMA}
MODES = ("sha256", "size", "none")


def _cache_path() -> Path:
    return cache_root() / "verified.json"


# this process's verdicts: real path -> [size, mtime_ns, inode, ctime_ns, sha256, VERDICT]; a file rewritten in place
# (even with its mtime set back) has another ctime, a file put in its place another inode
_VERIFIED: dict = {}
VERDICT = "hashed+validated"
_VERIFIED_NEW: set = set()  # verdicts not yet written to the cache file


def _cached_verdicts(fresh: bool = False) -> dict:
    """This machine's verdicts, when this user's own file holds them: verdicts someone else could have written are
    not believed (every file is hashed again, with one notice). ``fresh``: read the file again (another process of
    this machine may have verified a file since)."""
    if not _VERIFIED or fresh:
        _VERIFIED.update({k: v for k, v in _read_verdicts().items() if k not in _VERIFIED_NEW})
    return _VERIFIED


def _read_verdicts() -> dict:
    p = _cache_path()
    try:
        check_private(p, "shard verdict cache")
        return json.loads(p.read_text())
    except UnsafeCache as e:
        logging.getLogger(__name__).warning("%s", e)
    except (OSError, ValueError):
        pass
    return {}


def _stamp(path: str) -> list:
    st = os.stat(path)
    return [st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns]


def _remember(key: str, stamp: list, sha: str) -> None:
    _VERIFIED[key] = [*stamp, sha, VERDICT]
    _VERIFIED_NEW.add(key)


def _open_mapped(path: str):
    """(zero-copy source, stamp, mapped bytes) of a local file, its stamp read from the descriptor it is mapped from."""
    import mmap

    fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        stamp = [st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns]
        data = mmap.mmap(fd, 0, access=mmap.ACCESS_READ) if st.st_size else b""
    finally:
        os.close(fd)
    return pa.BufferReader(pa.py_buffer(data)), stamp, data


def open_verified_local(path: str, record: FileRecord, mode: str, kind: str, with_map: bool = False):
    """A local shard file as a zero-copy Arrow source whose bytes are the ones verified: the file is opened and its
    stamp read from that descriptor (``fstat``), and unless this machine holds a verdict for exactly that stamp (the
    file hashed and validated since it last changed), those very bytes are hashed and validated before they are
    returned. So a file replaced or rewritten after the reader's first check (a folder others can write) is never
    read unchecked. A file that someone writes *in place* while it is open is not covered (no reader can be):
    docs/files-from-others.md.

    Processes of one machine that open the same unverified file at once (ranks, loader workers) take turns on a
    per-file lock, and each looks at the machine's verdicts again once it holds it: one of them hashes the file,
    the others use its verdict. ``with_map``: (source, the memory map it reads) instead of the source."""
    src, data = _open_verified(path, record, mode, kind)
    return (src, data) if with_map else src


def _open_verified(path: str, record: FileRecord, mode: str, kind: str):
    import fcntl
    import hashlib

    src, stamp, data = _open_mapped(path)
    if mode == "none":
        return src, data
    if stamp[0] != record.bytes:
        raise ShardError(f"shard file {path}: {stamp[0]} bytes, index.json says {record.bytes} (it changed after "
                         "it was checked)")
    key = os.path.realpath(path)
    verdict = [*stamp, record.sha256, VERDICT]
    if mode != "sha256" or _cached_verdicts().get(key) == verdict:
        return src, data
    with _file_lock(record.sha256) as lock:
        if lock is not None:
            fcntl.flock(lock, fcntl.LOCK_EX)   # released when the lock file closes
        if _cached_verdicts(fresh=True).get(key) == verdict:
            return src, data
        if hashlib.sha256(data).hexdigest() != record.sha256:
            raise ShardError(f"shard file {path}: sha256 does not match index.json (it changed after it was checked)")
        problem = _validate_source(src, path, kind, record.bytes)
        if problem:
            raise ShardError(f"shard file {problem}")
        _remember(key, stamp, record.sha256)
        save_verdicts()
    return pa.BufferReader(pa.py_buffer(data)), data


class _file_lock:
    """The machine-wide lock of one shard file's verification (by its sha256), or None where the cache folder
    cannot hold it (then processes may hash the same file at once: only time is lost)."""

    def __init__(self, sha: str):
        self.sha, self.f = sha, None

    def __enter__(self):
        try:
            d = private_dir(cache_root() / "verify-locks", "cache")
            self.f = os.fdopen(open_lock(d / f"{self.sha[:32]}.lock"), "a+")
        except (OSError, UnsafeCache):
            self.f = None
        return self.f

    def __exit__(self, *exc):
        if self.f is not None:
            self.f.close()


PREFETCH_BODY_BYTES = 64 << 10   # of each batch's body: its metadata columns come first (a cams batch of 32 rows holds
                                 # ~25 KB of them before its JPEG bytes)


def prefetch_batch_heads(path: str, record: FileRecord) -> None:
    """Ask the kernel for every record batch's message header and the start of its body (``MADV_WILLNEED``: reads
    it issues together, into the page cache) before they are read one by one: on a cold disk, reading the metadata
    of thousands of batches in turn waits a disk round trip each. Called for every file of a folder before the
    first is read. A file that is not what index.json says is left to the checks that follow."""
    import mmap

    src, stamp, data = _open_mapped(path)
    if stamp[0] != record.bytes or not hasattr(data, "madvise"):
        return
    size = record.bytes
    try:
        blocks = batch_blocks(src, size)
    except MalformedIPC:
        return
    page = mmap.PAGESIZE
    for offset, meta_len in blocks:
        start = offset // page * page
        data.madvise(mmap.MADV_WILLNEED, start, min(size, offset + meta_len + PREFETCH_BODY_BYTES) - start)


def open_unverified_local(path: str, record: FileRecord, kind: str) -> pa.ipc.RecordBatchFileReader:
    """A local shard table *not yet hashed*, for reading its metadata columns before any sample of it is used
    (``datasets.source`` hashes the file at its first read and compares those columns with the bytes it hashed):
    its size against index.json, its schema and the absence of compressed bodies are checked here, and the reader
    of its columns validates them in full before using them (``datasets.source``, :func:`validate_table`)."""
    src, stamp, _ = _open_mapped(path)
    if stamp[0] != record.bytes:
        raise ShardError(f"shard file {path}: {stamp[0]} bytes, index.json says {record.bytes}")
    try:
        r = pa.ipc.open_file(src)
    except (pa.ArrowException, OSError) as e:
        raise ShardError(f"shard file {path}: not a readable Arrow IPC file ({str(e)[:160]})") from None
    check_table(r, path, kind, src, record.bytes)
    return r


def remember_verified(path: str, record: FileRecord) -> None:
    """Keep the verdict of a local file hashed and validated elsewhere (a download hashed while it was written)."""
    _remember(os.path.realpath(path), _stamp(path), record.sha256)


def save_verdicts() -> None:
    """Write this process's new verdicts to the per-machine cache once, after a batch of ``check_file`` calls
    (best effort: a read-only home only costs a re-hash in the next process)."""
    if not _VERIFIED_NEW:
        return
    import fcntl

    try:
        p = _cache_path()
        private_dir(p.parent, "cache")
        with os.fdopen(open_lock(p.with_name(p.name + ".lock")), "a+") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)   # merged with what other processes of this machine saved meanwhile
            merged = {**_read_verdicts(), **{k: _VERIFIED[k] for k in _VERIFIED_NEW}}
            atomic_write_json(p, merged, indent=None)
        _VERIFIED.update(merged)
        _VERIFIED_NEW.clear()
    except (OSError, UnsafeCache):  # an unusable cache only costs a re-hash in the next process
        pass


def check_file(fs, path: str, record: FileRecord, mode: str = "sha256", use_cache: bool = True,
               kind: str | None = None) -> str | None:
    """The problem of one shard file against its index record (``mode`` none: exists; size: + byte count;
    sha256: + content hash and, with the table ``kind``, :func:`validate_table`), as one line, or None. Shared by
    ``shards verify`` and every reader.

    A local file's sha256 verdict is kept per machine (``$VISIONPAD_CACHE/verified.json``, default
    ``~/.cache/visionpad``) under its size, modification time, inode and change time, so each file is hashed and
    validated once until it is rewritten, not by every process that opens it."""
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
        stamp = _stamp(path) if local else None
        if local and use_cache and _cached_verdicts().get(key) == [*stamp, record.sha256, VERDICT]:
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
        if kind is not None:
            problem = validate_file(fs, path, kind, record.bytes)
            if problem:
                return problem
        if local and kind is not None:
            _remember(key, stamp, record.sha256)
    return None


def check_table(reader: pa.ipc.RecordBatchFileReader, path: str, kind: str, source=None, size: int = 0) -> None:
    """ShardError unless an opened table is this toolkit's: its schema version and exact schema for ``kind``, and,
    given its ``source`` file of ``size`` bytes, no compressed body (checked on every open, before any batch is
    read: pyarrow decompresses a batch whole, whatever size its header claims)."""
    version = (reader.schema.metadata or {}).get(b"schema_version", b"").decode(errors="replace")
    if version != schema.SCHEMA_VERSION:
        raise ShardError(f"shard file {path}: schema_version is not {schema.SCHEMA_VERSION}")
    if not reader.schema.equals(TABLE_SCHEMAS[kind], check_metadata=False):
        raise ShardError(f"shard file {path}: its columns are not the {schema.SCHEMA_VERSION} {kind} schema")
    if source is not None:
        try:
            n = compressed_batches(source, size)
        except MalformedIPC as e:
            raise ShardError(f"shard file {path}: not a well-formed Arrow IPC file ({e})") from None
        if n:
            raise ShardError(f"shard file {path}: {n} record batch(es) with a compressed body: refused (prep writes "
                             "none, and a compressed body is decompressed whole when it is read)")


def validate_table(reader: pa.ipc.RecordBatchFileReader, path: str, columns=None) -> None:
    """Every record batch's buffers, offsets and values checked in full (Arrow's ``validate(full=True)``): a table
    whose offsets point past its buffers is refused here, once, instead of being read past them later. ``columns``:
    only those (the metadata columns of a file read before it is hashed)."""
    for i in range(reader.num_record_batches):
        try:
            b = reader.get_batch(i)
            (b.select(columns) if columns else b).validate(full=True)
        except (pa.ArrowException, OSError) as e:  # a corrupt message header is an ArrowIOError (an OSError)
            reason = str(e).splitlines()[0][:160] if str(e) else type(e).__name__
            raise ShardError(f"shard file {path}: record batch {i} is not valid Arrow data ({reason})") from None


def validate_file(fs, path: str, kind: str, size: int) -> str | None:
    """The problem of one table file (:func:`check_table` with its source, then :func:`validate_table`), or None."""
    try:
        with store.open_ipc_source(fs, path, size) as src:
            return _validate_source(src, path, kind, size)
    except OSError as e:
        return f"{path}: not a readable Arrow IPC file ({(str(e).splitlines() or [type(e).__name__])[0][:160]})"


def _validate_source(src, path: str, kind: str, size: int) -> str | None:
    """:func:`validate_file` of an open source."""
    try:
        r = pa.ipc.open_file(src)
        check_table(r, path, kind, src, size)
        validate_table(r, path)
    except ShardError as e:
        return str(e).removeprefix("shard file ")
    except (pa.ArrowException, OSError) as e:
        return f"{path}: not a readable Arrow IPC file ({(str(e).splitlines() or [type(e).__name__])[0][:160]})"
    return None


def verify(folder: Path | str, hashes: bool = True, workers: int | None = None) -> list[str]:
    """Every problem of a shard folder (local or a URI) as one line each, in index order (empty list = healthy).
    Files are checked ``workers`` at a time (default: every core): sha256 and Arrow's validation release the GIL,
    so threads hash on every core."""
    from concurrent.futures import ThreadPoolExecutor

    try:
        idx = read_index(folder)
    except ShardError as e:
        return [str(e)]
    fs, root, _ = store.filesystem(folder)

    def one(item) -> str | None:
        _, table, f = item
        p = f"{root}/{f.file}"
        problem = check_file(fs, p, f, "sha256" if hashes else "size", use_cache=False)  # always re-hash
        if not problem:
            problem = validate_file(fs, p, table, f.bytes)
        if not problem:
            with store.open_ipc_source(fs, p, f.bytes) as src:
                r = pa.ipc.open_file(src)
                if sum(r.get_batch(i).num_rows for i in range(r.num_record_batches)) != f.rows:
                    problem = f"{p}: row count differs from index.json ({f.rows})"
        return problem

    with ThreadPoolExecutor(max_workers=max(1, workers or os.cpu_count() or 1)) as pool:
        problems = [p for p in pool.map(one, list(idx.files())) if p]
    save_verdicts()
    return problems
