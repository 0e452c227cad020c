"""Upload a finished local shard folder to object storage (``visionpad prep --out s3://bucket/prefix``).

prep writes into a local staging folder first (the same crash-safe writer and resume as a local ``--out``; on Ray
the tasks upload their tables themselves and the folder holds only the done-records), then publishes it: each
shard's tables, then its done-record (on the store, a done-record means its tables are whole), the rejection lists,
and ``index.json`` last, so a reader never sees an index naming objects that are not all there. A shard whose
done-record on the store equals the local one and whose objects have the expected sizes is kept, so a publish
interrupted half-way resumes where it stopped. Objects of an earlier prep that the new index does not list are
deleted after it is written.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

from visionpad.io_utils import cache_root
from visionpad.shards import store
from visionpad.shards.errors import ShardError
from visionpad.shards.index import INDEX_NAME, OCC_MISSING_NAME, REJECTED_NAME, ShardIndex, ShardRecord

logger = logging.getLogger(__name__)


def default_staging(uri: str) -> Path:
    """Where prep stages a remote ``--out`` by default: ``$VISIONPAD_CACHE/prep-staging/<hash of the URI>``."""
    base = cache_root()
    return base / "prep-staging" / hashlib.sha256(uri.encode()).hexdigest()[:16]


def _on_store(fs, root: str, shard: ShardRecord, done_bytes: bytes) -> bool:
    if store.read_bytes(fs, f"{root}/{shard.name}.done.json") != done_bytes:
        return False
    return all(store.object_size(fs, f"{root}/{f.file}") == f.bytes for f in shard.files.values())


def publish(staging: Path, fs, root: str, index: ShardIndex, progress=None) -> dict:
    """Upload ``staging`` (a complete shard folder whose index is ``index``) to ``root`` on ``fs``.
    Returns counts: shards uploaded / kept, objects removed."""
    uploaded = kept = 0
    names = set()
    for sh in index.shards:
        names.add(sh.name)
        done = staging / f"{sh.name}.done.json"
        if _on_store(fs, root, sh, done.read_bytes()):
            kept += 1
            continue
        for f in sh.files.values():
            if (staging / f.file).exists():
                store.upload_file(fs, staging / f.file, f"{root}/{f.file}")
                continue
            # written to the store by its Ray task (no shared folder): it must be there, whole, before the index
            size = store.object_size(fs, f"{root}/{f.file}")
            if size != f.bytes:
                raise ShardError(f"{root}/{f.file}: expected on the store with {f.bytes} bytes (its task uploaded "
                                 f"it), found {'nothing' if size is None else size}")
        store.upload_file(fs, done, f"{root}/{done.name}")
        uploaded += 1
        if progress:
            progress(sh.name)
    extra = (index.cams_meta.file,) if index.cams_meta is not None else ()
    for name in (REJECTED_NAME, OCC_MISSING_NAME, *extra, INDEX_NAME):  # the index last
        store.upload_file(fs, staging / name, f"{root}/{name}")
    removed = 0
    for name in store.list_names(fs, root):
        if name.startswith("shard-") and name.split(".", 1)[0] not in names:
            store.retry(f"delete {root}/{name}", lambda p=f"{root}/{name}": fs.delete_file(p))
            removed += 1
    logger.info("published %s: %d shard(s) uploaded, %d already there, %d stale object(s) removed", root, uploaded,
                kept, removed)
    return {"uploaded_shards": uploaded, "kept_shards": kept, "removed_objects": removed}
