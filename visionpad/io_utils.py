"""Crash-safe file writing and hashing: temp file + fsync + rename, then fsync the directory."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

HASH_CHUNK_BYTES = 8 << 20


def cache_root() -> Path:
    """The per-machine cache folder: ``$VISIONPAD_CACHE``, default ``~/.cache/visionpad`` (verdicts, metadata,
    staging)."""
    return Path(os.environ.get("VISIONPAD_CACHE", Path.home() / ".cache" / "visionpad"))


def fsync_dir(path: Path) -> None:
    fd = os.open(str(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def tmp_path_for(path: Path) -> Path:
    """Temp name beside ``path``; a leftover from a killed run is recognisable and removable."""
    return path.with_name(f".{path.name}.tmp.{os.getpid()}")


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all: a failed write (a full disk) removes its temp file and
    leaves any earlier ``path`` as it was."""
    path = Path(path)
    tmp = tmp_path_for(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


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
    """Delete temp files left by killed writers (``.<name>.tmp.<pid>``); returns how many."""
    n = 0
    for p in folder.glob(".*.tmp.*"):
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
