"""Where the dataroot a shard folder was made from lies on this machine, without writing that path into the shards.

``index.json`` names its dataroot by a fingerprint of the tables (``source.dataroot_id``: sha256 over the version
folder's table files), not by a path: a published shard folder then tells nothing of the publisher's file system.
``prep`` remembers fingerprint -> path in this machine's cache (``$VISIONPAD_CACHE/dataroots.json``), so that
evaluation on the machine that prepared the shards finds the tables by itself; elsewhere the user names their own
copy (``visionpad evaluate --dataroot D``), and a copy whose tables are other tables is refused."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

from visionpad.io_utils import HASH_CHUNK_BYTES, UnsafeCache, atomic_write_json, cache_root, check_private, private_dir

logger = logging.getLogger(__name__)
REGISTRY_NAME = "dataroots.json"


def fingerprint(dataroot: Path | str, version: str) -> str:
    """16 hex digits of the sha256 over the names and bytes of ``<dataroot>/<version>/*.json`` (the devkit's tables)."""
    h = hashlib.sha256(version.encode())
    for p in sorted((Path(dataroot) / version).glob("*.json")):
        h.update(p.name.encode())
        with open(p, "rb") as f:
            while chunk := f.read(HASH_CHUNK_BYTES):
                h.update(chunk)
    return h.hexdigest()[:16]


def _registry() -> Path:
    return cache_root() / REGISTRY_NAME


def _read() -> dict:
    p = _registry()
    try:
        check_private(p, "dataroot registry")
        data = json.loads(p.read_text())
        return data if isinstance(data, dict) else {}
    except UnsafeCache as e:
        logger.warning("%s", e)
    except (OSError, ValueError):
        pass
    return {}


def remember(dataroot_id: str, dataroot: Path | str) -> None:
    """Record where this machine keeps the dataroot of ``dataroot_id`` (best effort: a read-only cache only means
    that evaluation needs ``--dataroot``)."""
    try:
        private_dir(cache_root(), "cache")
        atomic_write_json(_registry(), {**_read(), dataroot_id: str(Path(dataroot).resolve())})
    except (OSError, UnsafeCache) as e:
        logger.warning("could not record where the dataroot is (%s): evaluation will need --dataroot", e)


def locate(dataroot_id: str, version: str, given: str | None = None) -> str | None:
    """This machine's copy of the dataroot of ``dataroot_id``: ``given`` (checked: its tables must be the ones the
    shards were made from), else the one prep recorded here when it still holds those tables; None when unknown."""
    if given is not None:
        found = fingerprint(given, version) if dataroot_id else None
        if found is not None and found != dataroot_id:
            raise ValueError(f"--dataroot {given}: its {version} tables are not the ones the shards were prepared from "
                             f"(fingerprint {found}, the shards' {dataroot_id})")
        return given
    path = _read().get(dataroot_id)
    if path and (Path(path) / version).is_dir():
        return path
    return None
