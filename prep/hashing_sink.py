"""Streaming pieces of the shard writer: a file sink that hashes (and starts write-back) on helper
threads, and a reusable byte arena that files are read straight into (see shard_writer.py for why)."""

from __future__ import annotations

import hashlib
import os
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa

from .errors import PrepError

ARENA_INITIAL_BYTES = 16 << 20
SYNC_EVERY_BYTES = 16 << 20   # start write-back early so the final fsync has little left to do
_datasync = getattr(os, "fdatasync", os.fsync)  # macOS and Windows have no fdatasync


class HashingSink:
    """File-like sink for ``pa.PythonFile``: writes to ``fd`` and hashes exactly what it wrote.

    Hashing (in write order) and periodic ``fdatasync`` run on two helper threads. Arrow hands large
    buffers over zero-copy (a ``pa.Buffer`` that keeps its memory alive), so nothing is copied;
    the caller must not overwrite an arena before ``wait_for(mark())`` taken after its batch.
    """

    def __init__(self, fd: int):
        self.fd = fd
        self.h = hashlib.sha256()
        self.n = 0
        self.closed = False
        self._since_sync = 0
        self._queued = 0
        self._done = 0
        self._cv = threading.Condition()
        self._q: queue.Queue = queue.Queue()
        self._err: BaseException | None = None
        self._t = threading.Thread(target=self._work, name="shard-hash", daemon=True)
        self._t.start()
        self._sync_wanted = threading.Event()
        self._stop = False
        self._ts = threading.Thread(target=self._sync_loop, name="shard-sync", daemon=True)
        self._ts.start()

    def _sync_loop(self):
        # its own thread: a data sync waits on the disk, which must not stall the hashing
        while True:
            self._sync_wanted.wait()
            self._sync_wanted.clear()
            if self._stop:
                return
            try:
                _datasync(self.fd)
            except OSError as e:
                self._err = e

    def _work(self):
        while True:
            item = self._q.get()
            if item is None:
                return
            try:
                if self._err is None:
                    self.h.update(item)
            except BaseException as e:  # re-raised in the writer's thread by wait_for()
                self._err = e
            del item  # release the buffer before waking the writer, which may reuse it
            with self._cv:
                self._done += 1
                self._cv.notify_all()

    def _put(self, item) -> None:
        self._queued += 1
        self._q.put(item)

    def write(self, b):
        mv = memoryview(b).cast("B")
        done = 0
        while done < mv.nbytes:
            done += os.write(self.fd, mv[done:])
        self._put(mv)
        self.n += mv.nbytes
        self._since_sync += mv.nbytes
        if self._since_sync >= SYNC_EVERY_BYTES:
            self._sync_wanted.set()
            self._since_sync = 0
        return mv.nbytes

    def mark(self) -> int:
        return self._queued

    def wait_for(self, mark: int) -> None:
        """Block until everything queued before ``mark`` is hashed; re-raise a helper error."""
        with self._cv:
            self._cv.wait_for(lambda: self._done >= mark)
        if self._err is not None:
            raise self._err

    def finish(self) -> str:
        self.wait_for(self.mark())
        self._q.put(None)
        self._t.join()
        self._stop = True
        self._sync_wanted.set()
        self._ts.join()
        if self._err is not None:
            raise self._err
        return self.h.hexdigest()

    def flush(self):
        pass

    def tell(self):
        return self.n

    def close(self):
        self.closed = True

    def writable(self):
        return True


def will_need(paths) -> None:
    """Ask the kernel to start reading these files into the page cache (asynchronously), so a
    cold disk streams ahead of the batch being read; a no-op where posix_fadvise does not exist."""
    if not hasattr(os, "posix_fadvise"):
        return
    for p in paths:
        if p is None:
            continue
        try:
            fd = os.open(p, os.O_RDONLY)
        except OSError:
            continue  # reported by the real read, with its name
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_WILLNEED)
        finally:
            os.close(fd)


def open_for_read(path: Path, files, kind: str):
    """(unbuffered file, size) of a source file of the dataroot ``files`` (``visionpad.safe_files.SourceFiles``:
    inside its root, a regular file, at most its kind's bytes); PrepError naming the file otherwise."""
    from visionpad.safe_files import UnsafeFile

    try:
        return files.open(path, kind)
    except UnsafeFile as e:
        raise PrepError(str(e)) from None
    except OSError as e:
        raise PrepError(f"{path}: cannot open it ({e.strerror or e}); it passed the preflight, so it changed "
                        "during the run") from e


class Arena:
    """The values of one ``large_binary`` column for one batch, in one reusable buffer."""

    def __init__(self):
        self.buf = bytearray(ARENA_INITIAL_BYTES)
        self.offsets = [0]

    def _reserve(self, n: int) -> memoryview:
        end = self.offsets[-1] + n
        if end > len(self.buf):
            # a new buffer rather than resizing: views of the old one may still be alive
            bigger = bytearray(max(end, 2 * len(self.buf)))
            bigger[:self.offsets[-1]] = memoryview(self.buf)[:self.offsets[-1]]
            self.buf = bigger
        return memoryview(self.buf)[self.offsets[-1]:end]

    def read_files(self, paths: list, pool: ThreadPoolExecutor, opener) -> None:
        """Append the files' bytes (``None``: an empty value), read straight into the arena,
        several files at once: a cold disk serves concurrent reads much faster than one by one.
        ``opener(path)``: (file, size), the size checked before anything is allocated (:func:`open_for_read`)."""
        files = []
        try:
            for p in paths:
                f, n = (None, 0) if p is None else opener(p)
                files.append((p, f, n))
            start = self.offsets[-1]
            self._reserve(sum(n for _, _, n in files)).release()
            slots = []
            for p, f, n in files:
                slots.append((p, f, start, n))
                start += n
            for _ in pool.map(self._fill, slots):
                pass
            for _, _, n in files:
                self.offsets.append(self.offsets[-1] + n)
        finally:
            for _, f, _ in files:
                if f is not None:
                    f.close()

    def _fill(self, slot) -> None:
        path, f, start, size = slot
        if f is None:
            return
        with memoryview(self.buf)[start:start + size] as view:
            got = 0
            while got < size:
                try:
                    n = f.readinto(view[got:])
                except OSError as e:
                    raise PrepError(f"{path}: read failed ({e.strerror or e})") from e
                if not n:
                    raise PrepError(f"{path}: file shrank while being read ({got} of {size} bytes)")
                got += n

    def view(self, i: int) -> memoryview:
        return memoryview(self.buf)[self.offsets[i]:self.offsets[i + 1]]

    def size(self, i: int) -> int:
        return self.offsets[i + 1] - self.offsets[i]

    def __len__(self):
        return len(self.offsets) - 1

    def array(self) -> pa.Array:
        """Zero-copy ``large_binary`` array over the arena."""
        off = np.asarray(self.offsets, dtype=np.int64)
        data = memoryview(self.buf)[:self.offsets[-1]]
        return pa.LargeBinaryArray.from_buffers(pa.large_binary(), len(self), [None, pa.py_buffer(off),
                                                                               pa.py_buffer(data)])

    def clear(self) -> None:
        self.offsets = [0]
