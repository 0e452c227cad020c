"""Crash-safe file writing and hashing: temp file + fsync + rename, then fsync the directory."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import os
import stat
import tempfile
from pathlib import Path

HASH_CHUNK_BYTES = 8 << 20


def cache_root() -> Path:
    """The per-machine cache folder: ``$VISIONPAD_CACHE``, default ``~/.cache/visionpad`` (verdicts, metadata,
    staging)."""
    return Path(os.environ.get("VISIONPAD_CACHE", Path.home() / ".cache" / "visionpad"))


class UnsafeCache(ValueError):
    """A cache folder or file that another user could have written (its contents are not trusted)."""


def check_private(path: Path | str, what: str) -> Path:
    """``path`` when it is this user's own folder or file that nobody else can write (not a symlink, owned by this
    user, not group- or world-writable), else UnsafeCache naming it and why: a cache whose contents someone else
    could plant (a compiled extension that would be loaded, metadata or verdicts that would be believed)."""
    path = Path(path)
    st = os.lstat(path)
    why = None
    if stat.S_ISLNK(st.st_mode):
        why = "it is a symbolic link"
    elif hasattr(os, "getuid") and st.st_uid != os.getuid():
        why = f"it belongs to uid {st.st_uid}, not to this user ({os.getuid()})"
    elif st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        why = f"others can write it (mode {stat.S_IMODE(st.st_mode):o}; chmod go-w it)"
    if why:
        raise UnsafeCache(f"{what} {path}: not used, {why}")
    return path


def private_dir(path: Path | str, what: str) -> Path:
    """``path`` as a folder of this user's that nobody else can write: created (mode 0700) when absent, checked
    (:func:`check_private`) when present."""
    path = Path(path)
    try:
        path.mkdir(parents=True, mode=0o700)
    except FileExistsError:
        pass
    return check_private(path, what)


def fsync_dir(path: Path) -> None:
    fd = os.open(str(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def create_tmp(path: Path) -> tuple[int, Path]:
    """(open fd, name) of a new temp file beside ``path``, created exclusively (``mkstemp``: never an existing file or
    a link someone planted at a predictable name), mode 0644; a leftover of a killed run is recognisable
    (``.<name>.tmp.<pid>.<random>``) and removable (:func:`remove_stale_tmp`)."""
    path = Path(path)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.tmp.{os.getpid()}.", dir=path.parent)
    os.fchmod(fd, 0o644)
    return fd, Path(name)


def open_lock(path: Path | str) -> int:
    """An fd of the lock file ``path`` opened for reading and writing, created when absent, never through a
    symbolic link and only when it is a regular file (UnsafeCache otherwise: locking and writing it would change
    another file)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0), 0o644)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise UnsafeCache(f"lock file {path}: not used, it is a symbolic link") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise UnsafeCache(f"lock file {path}: not used, it is not a regular file")
    return fd


@contextlib.contextmanager
def atomic_file(path: Path | str):
    """A binary file to write ``path`` through, whole or not at all: written beside it, fsynced and renamed over it
    when the block ends; an error in the block (a full disk) removes the temp file and leaves any earlier ``path``
    as it was. A symbolic link at ``path`` is replaced, never written through."""
    path = Path(path)
    fd, tmp = create_tmp(path)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all (:func:`atomic_file`)."""
    with atomic_file(path) as f:
        f.write(data)


def write_no_follow(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` (created or truncated), never through a symbolic link (OSError naming ``path``
    then): for outputs that are re-created rather than kept crash-safe (rendered images), without an fsync each."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0), 0o644)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise UnsafeCache(f"{path}: a symbolic link, not written through") from None
        raise
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def atomic_write_json(path: Path | str, obj, indent: int | None = 1) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=indent, sort_keys=False) + "\n").encode())


def write_png(path: Path | str, img) -> None:
    """A BGR/gray uint8 array as a PNG, atomically (parent folders created)."""
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.tobytes())


def sha256_file(path: Path | str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(HASH_CHUNK_BYTES)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def remove_stale_tmp(folder: Path) -> int:
    """Delete temp files left by killed writers (``.<name>.tmp.<pid>.<random>``); returns how many (a symbolic link
    there is removed, never what it points to)."""
    n = 0
    for p in folder.glob(".*.tmp.*"):
        if p.is_dir() and not p.is_symlink():
            continue
        p.unlink(missing_ok=True)
        n += 1
    return n


def cached_json(path: Path | str, fn):
    """``fn()`` once: its JSON-able result is written atomically to ``path``, and read back on every later
    call (experiments that continue where they stopped)."""
    import json

    path = Path(path)
    if not path.exists():
        atomic_write_json(path, fn())
    return json.loads(path.read_text())


# what ``torch.load(weights_only=True)`` raises on bytes that are not a torch archive of tensors (its zip reader,
# its restricted unpickler, its storage offsets)
TORCH_LOAD_ERRORS = (RuntimeError, EOFError, ValueError, IndexError, KeyError, TypeError, AttributeError, OSError,
                     __import__("pickle").UnpicklingError, __import__("zipfile").BadZipFile)


def check_torch_archive(payload: bytes, where: str, max_bytes: int) -> None:
    """ValueError unless a ``torch.save`` file's zip archive holds only stored entries (torch writes no compressed
    one; a DEFLATE entry would be inflated whole by ``torch.load``, whatever its size on disk) of at most
    ``max_bytes`` together. A payload that is not a zip (torch's legacy format) is left to ``torch.load``."""
    import zipfile

    if not payload.startswith(b"PK"):
        return
    try:
        with zipfile.ZipFile(io.BytesIO(payload)) as z:
            infos = z.infolist()
    except (zipfile.BadZipFile, ValueError) as e:
        raise ValueError(f"{where}: not a readable torch archive ({e})") from None
    packed = [i.filename for i in infos if i.compress_type != zipfile.ZIP_STORED]
    if packed:
        raise ValueError(f"{where}: {len(packed)} compressed entr{'y' if len(packed) == 1 else 'ies'} (first "
                         f"{packed[0]!r:.80}): refused, torch.save writes none and torch.load would inflate it whole")
    total = sum(i.file_size for i in infos)
    if total > max_bytes:
        raise ValueError(f"{where}: its entries hold {total} bytes, more than {max_bytes}: refused")
