"""``ShardSource``: the dataset's reader of a shard folder (local, memory-mapped; or any pyarrow.fs URI such as
s3://...), through the shard format package ``visionpad.shards``.

A remote folder is read through local copies (``cache_dir``, else ``$VISIONPAD_SHARD_CACHE``, else
``$VISIONPAD_CACHE/shards``), downloaded once and verified while they are written, then memory-mapped like a local
folder by every later epoch and process (``shards.store``); or, asked for with ``none``, in place (every read
retried, re-fetched each epoch, hashed once when opened). A local file is re-checked on every open when it changed
since its verdict (``shards.verify.open_verified_local``).

Workers open files lazily (open handles are never pickled); the per-image metadata (``datasets.meta``) is built once
per machine and memory-mapped by every rank and worker, so it is shared rather than copied.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pyarrow as pa

import pyarrow.fs as pafs

from visionpad.io_utils import cache_root
from visionpad.safe_paths import redact
from visionpad.shards import store
from visionpad.shards.errors import ShardError
from visionpad.shards.index import FileRecord, read_index
from visionpad.shards.verify import (MODES, check_file, check_table, open_unverified_local, open_verified_local,
                                     prefetch_batch_heads, remember_verified, save_verdicts, validate_file,
                                     validate_table)

from . import meta

IN_PLACE = "none"   # VISIONPAD_SHARD_CACHE=none: a remote folder read in place
# when a local file is hashed: at its first read, by the process that reads it (a rank starts without waiting for
# shards it will not read; its metadata columns, read before, are compared with the hashed bytes then), or every file
# when the source opens. A remote folder is always checked when it opens (its local copies are made then).
VERIFY_AT = ("first-read", "open")


def _shard_cache(source: str, cache_dir: str | None) -> str | None:
    """Where the local verified copies of a remote folder live: ``cache_dir``, else ``$VISIONPAD_SHARD_CACHE``, else
    ``$VISIONPAD_CACHE/shards``; None (read in place) when either says ``none``. In place, bytes are hashed once when
    the folder is opened and read from the store afterwards, where they can change (one warning says so); a local
    copy is re-checked on every open like any local file."""
    chosen = cache_dir or os.environ.get("VISIONPAD_SHARD_CACHE") or ""
    if chosen == IN_PLACE:
        logging.getLogger(__name__).warning(
            "%s: read in place from the store (shard cache 'none'): its files are hashed once when opened, and "
            "bytes that change on the store afterwards are not checked again", source)
        return None
    return chosen or str(cache_root() / "shards")


class ShardSource:
    def __init__(self, source: str, verify: str = "sha256", cache_dir: str | None = None,
                 verify_at: str = "first-read"):
        if verify not in MODES:
            raise ValueError(f"verify must be one of {', '.join(MODES)}, got {verify!r}")
        if verify_at not in VERIFY_AT:
            raise ValueError(f"verify_at must be one of {', '.join(VERIFY_AT)}, got {verify_at!r}")
        self.source = redact(str(source))  # how messages name it: an s3:// URI without its query (credentials)
        self.fs, self.root, self.local = store.filesystem(source)
        self.index = read_index(source)
        if verify == "none":
            logging.getLogger(__name__).warning("%s: shard files are read without checking their size or sha256 "
                                                "(verify='none')", self.source)
        self.verify = verify
        self.cache_dir = None if self.local else _shard_cache(self.source, cache_dir)
        self.verify_at = verify_at if self.local and verify == "sha256" else "open"
        self.shards = self.index.shards
        self._copies = {}  # file name -> verified local copy (a remote source with a cache)

        def check_files():  # under the metadata lock: concurrent ranks of one machine hash each file once
            for _, kind, f in self.index.files():
                if self.cache_dir:
                    self._copies[f.file] = self._cached_copy(f, verify, kind)
                else:  # first-read: present and of its size now, hashed when it is first read
                    self._check_file(f, "size" if self.verify_at == "first-read" else verify, kind)
            save_verdicts()

        self.fingerprint = self.index.fingerprint
        self._readers = {}
        self._jpeg_batches = {}
        self._kf_tables = {}
        self._maps = {}   # (shard, table) -> (its memory map, the map's address): for will_need
        self.meta = None
        rows = sum(sh.files["cams"].rows for sh in self.shards)
        self.meta, self.built_meta = meta.shared(
            self.fingerprint, rows, self._meta_tables, check_files)
        self.drop_handles()  # reopened lazily per worker

    @property
    def reads_remotely(self) -> bool:
        """Whether samples are read from the remote store itself (a remote source without a local cache)."""
        return not self.local and not self._copies

    def _path(self, name):
        return f"{self.root}/{name}"

    def _meta_tables(self) -> list[pa.Table]:
        """Every shard's metadata columns for the metadata build: from cams_meta.arrow when the folder has it (one
        contiguous file, hashed and validated in full now), else each shard's cams table (memory-mapped); with first-read
        verification each cams file's batch heads are asked for first, all files at once
        (``verify.prefetch_batch_heads``). Either way each shard's rows are compared with its hashed cams bytes at
        its first read (:meth:`reader`)."""
        if self.index.cams_meta is not None:
            return self._sidecar_tables()
        if self.verify_at == "first-read":
            for sh in self.shards:
                f = sh.files["cams"]
                prefetch_batch_heads(self._path(f.file), f)
        return [self._meta_reader(i).read_all() for i in range(len(self.shards))]

    def _sidecar_tables(self) -> list[pa.Table]:
        """cams_meta.arrow's record batch of every shard, each checked to hold that shard's number of rows."""
        f = self.index.cams_meta
        r, _ = self._open_table(f, "cams_meta")
        p = self._path(f.file)
        if r.num_record_batches != len(self.shards):
            raise ShardError(f"shard file {p}: {r.num_record_batches} record batches, expected one per shard "
                             f"({len(self.shards)})")
        tables = []
        for i, sh in enumerate(self.shards):
            b = r.get_batch(i)
            if b.num_rows != sh.files["cams"].rows:
                raise ShardError(f"shard file {p}: batch {i} holds {b.num_rows} rows, {sh.name}'s cams table "
                                 f"{sh.files['cams'].rows}")
            tables.append(pa.Table.from_batches([b]))
        return tables

    def _meta_reader(self, shard: int) -> pa.ipc.RecordBatchFileReader:
        """The cams reader the metadata is built from: with first-read verification a file not yet hashed (its
        columns are compared with the hashed bytes at the first read, :meth:`reader`)."""
        if self.verify_at == "first-read":
            f = self.shards[shard].files["cams"]
            r = open_unverified_local(self._path(f.file), f, "cams")
            validate_table(r, self._path(f.file), meta.META_COLUMNS)  # the columns read now, in full
            return r
        return self.reader(shard)[0]

    def _check_file(self, f: FileRecord, verify, kind: str):
        problem = check_file(self.fs, self._path(f.file), f, verify, kind=kind)
        if problem:
            raise ShardError(f"shard file {problem}")

    def _cached_copy(self, f: FileRecord, verify, kind: str) -> str:
        """The local copy of a remote file (downloaded if absent, hashed while downloading); a copy found in the
        cache is checked like a local file, and one that no longer verifies is downloaded again."""
        for _ in range(2):
            p, fresh = store.download_to_cache(self.fs, self._path(f.file), f, self.cache_dir)
            if fresh:  # hashed while it was written: validated once, and its verdict kept
                problem = validate_file(pafs.LocalFileSystem(), str(p), kind, f.bytes)
                if problem:
                    Path(p).unlink(missing_ok=True)
                    raise ShardError(f"shard file {problem}")
                remember_verified(str(p), f)
                return str(p)
            if check_file(pafs.LocalFileSystem(), str(p), f, verify, kind=kind) is None:
                return str(p)
            logging.getLogger(__name__).warning("%s: cached copy of %s does not verify; downloading it again", p,
                                                self._path(f.file))
            Path(p).unlink(missing_ok=True)
        raise ShardError(f"shard file {self._path(f.file)}: its cached copy in {self.cache_dir} does not verify")

    def reader(self, shard: int, kind: str = "cams") -> pa.ipc.RecordBatchFileReader:
        key = (shard, kind)
        r = self._readers.get(key)
        if r is None:
            f = self.shards[shard].files[kind]
            p = self._path(f.file)
            r, mapped = self._open_table(f, kind)
            if hasattr(mapped, "madvise"):
                self._maps[key] = (mapped, pa.py_buffer(mapped).address)
            if kind == "cams" and self.meta is not None:   # the metadata in use is these hashed bytes' own
                meta.check_shard(self.meta, shard, r, f"shard file {p}")
            starts = np.cumsum([0] + [r.get_batch(i).num_rows for i in range(r.num_record_batches)])
            self._readers[key] = r = (r, starts)
        return r

    def _open_table(self, f: FileRecord, kind: str):
        """(reader, its memory map or None) of one table file of the index, checked as :func:`check_table` does:
        a local file or the local copy of a remote one has its stamp checked on every open and is re-verified when
        it changed since it was checked (others may write it); a remote one in place is read through the store."""
        p = self._path(f.file)
        mapped = None
        try:
            if f.file in self._copies or self.local:
                src, mapped = open_verified_local(self._copies.get(f.file, p), f, self.verify, kind, with_map=True)
            else:
                src = store.open_ipc_source(self.fs, p, f.bytes)
            r = pa.ipc.open_file(src)
        except pa.ArrowInvalid as e:
            raise ShardError(f"shard file {p}: not a readable Arrow IPC file ({e})") from None
        except OSError as e:
            raise store.remote_error(p, e) from None
        check_table(r, p, kind, src, f.bytes)
        return r, mapped

    def drop_handles(self) -> None:
        """Forget open files and cached tables (each DataLoader worker reopens its own)."""
        self._readers, self._jpeg_batches, self._kf_tables, self._maps = {}, {}, {}, {}

    def will_need(self, rows) -> None:
        """Ask the kernel for the JPEG bytes of these images (global rows of ``meta``) at once, before they are
        decoded one by one (``MADV_WILLNEED``): on a cold disk a memory-mapped image is otherwise read in a chain of
        page faults, a disk round trip each, and one sample's images in turn."""
        import mmap

        m = self.meta
        for r in rows:
            shard = int(m.shard[r])
            view = self.jpeg(shard, int(m.row[r]))       # opens (and verifies) the shard on its first read
            mapped = self._maps.get((shard, "cams"))
            if mapped is None or not len(view):
                continue
            mp, base = mapped
            start = view.ctypes.data - base
            if start < 0 or start + len(view) > len(mp):   # not a view of this map: nothing to ask for
                continue
            aligned = start // mmap.PAGESIZE * mmap.PAGESIZE
            mp.madvise(mmap.MADV_WILLNEED, aligned, start + len(view) - aligned)

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_maps"] = {}
        d["_readers"] = {}
        d["_jpeg_batches"] = {}
        d["_kf_tables"] = {}
        return d

    def _jpeg_batch(self, shard: int, b: int):
        """(offsets int64 [rows+1], data uint8) views of one record batch's JPEG column, cached:
        pyarrow object creation per image cost more than decoding a small JPEG."""
        key = (shard, b)
        hit = self._jpeg_batches.get(key)
        if hit is None:
            r, _ = self.reader(shard)
            arr = r.get_batch(b).column("jpeg")
            off = np.frombuffer(arr.buffers()[1], np.int64, count=len(arr) + 1, offset=8 * arr.offset)
            data = np.frombuffer(arr.buffers()[2], np.uint8)
            if len(self._jpeg_batches) > 256:  # bounded: views pin pages of the memory map only
                self._jpeg_batches.clear()
            self._jpeg_batches[key] = hit = (off, data)
        return hit

    def jpeg(self, shard: int, row: int) -> np.ndarray:
        """Read-only uint8 view of one image's JPEG bytes (zero-copy from the memory map)."""
        _, starts = self.reader(shard)
        b = int(np.searchsorted(starts, row, side="right") - 1)
        off, data = self._jpeg_batch(shard, b)
        i = row - int(starts[b])
        return data[int(off[i]):int(off[i + 1])]

    def keyframe_table(self, shard: int) -> pa.Table:
        """Zero-copy table over the memory map, cached (samples read their key frame row from it)."""
        t = self._kf_tables.get(shard)
        if t is None:
            r, _ = self.reader(shard, "keyframes")
            self._kf_tables[shard] = t = r.read_all()
        return t

    def shard_name(self, shard: int) -> str:
        return self.shards[shard].name
