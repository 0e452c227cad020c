"""``cams_meta.arrow``: every shard's per-image metadata columns in one file beside the shards (``shards.schema``),
written after the shards and before the index.

A reader needs the metadata of every image before its first sample; in the cams tables it sits in each record
batch's head, between the batches' JPEG bytes, so a cold start reads it with one disk seek per batch (thousands at
nuScenes trainval's size). Here it is one contiguous file of ~0.3 KB per image, read in one pass.
"""

from __future__ import annotations

import logging
from pathlib import Path

import pyarrow as pa

from visionpad.io_utils import atomic_file, sha256_file
from visionpad.shards.index import FileRecord
from visionpad.shards.schema import CAMS_META_COLUMNS, CAMS_META_NAME, CAMS_META_SCHEMA

logger = logging.getLogger(__name__)


def shard_metadata(cams_path: Path) -> pa.RecordBatch:
    """One shard's metadata columns as one record batch (the JPEG column is memory-mapped, never read)."""
    with pa.memory_map(str(cams_path), "r") as src:
        t = pa.ipc.open_file(src).read_all().select(list(CAMS_META_COLUMNS))
        t = t.cast(CAMS_META_SCHEMA).combine_chunks()
        batches = t.to_batches()
        return batches[0] if batches else pa.RecordBatch.from_pylist([], schema=CAMS_META_SCHEMA)


def write_cams_meta(out: Path, cams_files: list[str]) -> FileRecord | None:
    """Write OUT/cams_meta.arrow from the shards' cams tables (``cams_files``: file names in index order), whole or
    not at all (temp + fsync + rename); its index record, or None when a cams file is not in ``out`` (a shard a Ray
    task wrote to the object store directly: readers then build the metadata from the cams tables)."""
    out = Path(out)
    if not all((out / f).is_file() for f in cams_files):
        logger.info("%s: not every cams table is in this folder: no %s (readers use the cams tables)", out,
                    CAMS_META_NAME)
        return None
    path = out / CAMS_META_NAME
    rows = 0
    with atomic_file(path) as f, pa.ipc.new_file(f, CAMS_META_SCHEMA) as w:
        for name in cams_files:   # one record batch per shard, in index order
            batch = shard_metadata(out / name)
            w.write_batch(batch)
            rows += batch.num_rows
    return FileRecord(CAMS_META_NAME, rows, path.stat().st_size, sha256_file(path))
