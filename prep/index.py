"""The shard index (``index.json``, written last) and verification of a shard folder."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa

from visionpad.io_utils import sha256_file
from visionpad.prep import schema
from visionpad.prep.errors import ShardError

INDEX_NAME = "index.json"
REJECTED_NAME = "rejected.jsonl"
OCC_MISSING_NAME = "occupancy_missing.jsonl"  # key frames without a labels.npz under --occ-root


def read_index(folder: Path | str) -> dict:
    p = Path(folder) / INDEX_NAME
    if not p.exists():
        raise ShardError(f"{p}: no index.json (not a shard folder, or prep did not finish)")
    try:
        idx = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ShardError(f"{p}: not valid JSON ({e})") from e
    if idx.get("schema_version") != schema.SCHEMA_VERSION:
        raise ShardError(f"{p}: schema_version {idx.get('schema_version')!r}, this toolkit reads {schema.SCHEMA_VERSION!r}")
    return idx


def verify(folder: Path | str, hashes: bool = True) -> list[str]:
    """Every problem of a shard folder as one line each (empty list = healthy)."""
    folder = Path(folder)
    try:
        idx = read_index(folder)
    except ShardError as e:
        return [str(e)]
    problems = []
    expected = {"cams": schema.CAM_SCHEMA, "keyframes": schema.KEYFRAME_SCHEMA}
    for sh in idx["shards"]:
        for kind, f in sh["files"].items():
            p = folder / f["file"]
            if not p.exists():
                problems.append(f"{p}: missing (listed in index.json)")
                continue
            if p.stat().st_size != f["bytes"]:
                problems.append(f"{p}: {p.stat().st_size} bytes, index.json says {f['bytes']}")
                continue
            if hashes and sha256_file(p) != f["sha256"]:
                problems.append(f"{p}: sha256 does not match index.json (file changed or corrupt)")
                continue
            try:
                with pa.memory_map(str(p), "r") as src:
                    r = pa.ipc.open_file(src)
                    if not r.schema.equals(expected[kind], check_metadata=False):
                        problems.append(f"{p}: schema differs from {schema.SCHEMA_VERSION} {kind} schema")
                    elif r.schema.metadata.get(b"schema_version", b"").decode() != schema.SCHEMA_VERSION:
                        problems.append(f"{p}: schema_version metadata is not {schema.SCHEMA_VERSION}")
                    elif sum(r.get_batch(i).num_rows for i in range(r.num_record_batches)) != f["rows"]:
                        problems.append(f"{p}: row count differs from index.json ({f['rows']})")
            except pa.ArrowInvalid as e:
                problems.append(f"{p}: not a readable Arrow IPC file ({e})")
    return problems
