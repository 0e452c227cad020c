"""What made each cached piece of the experiment, so that a piece is reused only where the same inputs would make it
again: its key is a fingerprint of the config it ran with, the code version (the toolkit's sources, torch and
numpy) and the fingerprints of its data (a shard folder's index fingerprint, a checkpoint's sha256).

A run folder records its key in ``made_by.json``; a folder with another key, or with none (an earlier toolkit's),
is removed before the piece runs again. A result JSON carries its key as ``made_by``; one with another key is made
again. So a rebuilt world, another fine-tune config or another code version re-runs exactly what depends on it.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import shutil
from functools import lru_cache
from pathlib import Path

from visionpad.io_utils import atomic_write_json

KEY_FILE = "made_by.json"
# the toolkit's packages (prep/, datasets/ and train/ are mapped into visionpad by package-dir) and the files of
# theirs that can change a number: sources, the compiled rasterizer's C++, the embedded data
PACKAGES = ("visionpad", "visionpad.prep", "visionpad.datasets", "visionpad.train")
SOURCE_SUFFIXES = (".py", ".cpp", ".h", ".json")


@lru_cache(maxsize=1)
def code_version() -> str:
    """16 hex digits over the toolkit's source files (relative path and bytes), torch's and numpy's versions."""
    import numpy
    import torch

    h = hashlib.sha256(f"torch {torch.__version__} numpy {numpy.__version__}".encode())
    seen = set()
    for name in PACKAGES:
        root = Path(importlib.import_module(name).__file__).parent.resolve()
        for p in sorted(root.rglob("*")):
            if p.suffix in SOURCE_SUFFIXES and p.is_file() and "__pycache__" not in p.parts and p not in seen:
                seen.add(p)
                h.update(f"{name}/{p.relative_to(root).as_posix()}\0".encode())
                h.update(p.read_bytes())
    return h.hexdigest()[:16]


def key_of(**parts) -> str:
    """16 hex digits of the canonical JSON of ``parts`` (the code version is always one of them)."""
    blob = json.dumps({**parts, "code": code_version()}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@lru_cache(maxsize=256)
def _sha256(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def file_key(path) -> str:
    """The sha256 (16 hex digits) of a file's bytes, e.g. the checkpoint a fine-tune starts from; "scratch" as is."""
    if str(path) in ("", "scratch"):
        return "scratch"
    p = Path(path)
    if p.is_dir():  # an export folder: its files in order
        return hashlib.sha256("".join(file_key(f) for f in sorted(p.iterdir()) if f.is_file()).encode()
                              ).hexdigest()[:16]
    st = p.stat()
    return _sha256(str(p.resolve()), st.st_size, st.st_mtime_ns)


def folder_made_by(folder: Path) -> str | None:
    try:
        return json.loads((Path(folder) / KEY_FILE).read_text())["key"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def keep_folder_of(folder: Path, key: str, stage=None) -> None:
    """Leave ``folder`` holding only a piece ``key`` made (or an interrupted start of one): one made by anything
    else is removed, then the key is recorded."""
    folder = Path(folder)
    had = folder_made_by(folder)
    if folder.exists() and had != key:
        if stage:
            stage(f"{folder}: made by {had or 'an earlier toolkit'}, not {key}: made again")
        shutil.rmtree(folder)
    if had != key:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_json(folder / KEY_FILE, {"key": key, "code": code_version()})


def keyed_json(path: Path, key: str, make) -> dict:
    """``make()``'s JSON-able result, kept at ``path`` with ``made_by`` = ``key`` and read back while the key is the
    same; made again when it differs."""
    path = Path(path)
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = None
        if isinstance(old, dict) and old.get("made_by") == key:
            return old
    atomic_write_json(path, {**make(), "made_by": key})
    return json.loads(path.read_text())  # as every later call reads it back
