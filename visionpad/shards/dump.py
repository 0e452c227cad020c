"""What ``visionpad shards info`` and ``visionpad shards dump`` print: a summary row per shard, and one record per
camera image (everything but the JPEG bytes), from a local folder or a URI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from visionpad.shards import store
from visionpad.shards.errors import ShardError
from visionpad.shards.index import ShardIndex, read_index
from visionpad.shards.verify import check_file, check_table, save_verdicts

DUMP_COLUMNS = ["token", "scene_name", "channel", "timestamp_us", "is_key_frame", "prev_token", "next_token",
                "K", "T_ego_cam", "T_global_ego"]


def info_rows(folder: Path | str) -> tuple[ShardIndex, list[dict]]:
    idx = read_index(folder)
    rows = [{"shard": sh.name, "scenes": len(sh.scenes), "images": sh.files["cams"].rows,
             "keyframes": sh.files["keyframes"].rows, "MB": round(sh.nbytes() / 2**20, 2)} for sh in idx.shards]
    return idx, rows


def iter_dump(folder: Path | str):
    """One dict per camera image (no JPEG bytes); matrices as nested lists. Each table is read only after the
    reader's own checks: its size and sha256 against index.json, no compressed body, every batch valid Arrow data
    (``verify.check_file``, the verdict kept per machine), and its schema again on this open."""
    idx = read_index(folder)
    fs, root, _ = store.filesystem(folder)
    for sh in idx.shards:
        f = sh.files["cams"]
        path = f"{root}/{f.file}"
        problem = check_file(fs, path, f, "sha256", kind="cams")
        save_verdicts()
        if problem:
            raise ShardError(problem)
        with store.open_ipc_source(fs, path, f.bytes) as src:
            reader = pa.ipc.open_file(src)
            check_table(reader, path, "cams", src, f.bytes)
            table = reader.read_all().select(DUMP_COLUMNS)
            for row in table.to_pylist():
                row["scene"] = row.pop("scene_name")
                row["K"] = np.asarray(row["K"]).reshape(3, 3).tolist()
                row["T_ego_cam"] = np.asarray(row["T_ego_cam"]).reshape(4, 4).tolist()
                row["T_global_ego"] = np.asarray(row["T_global_ego"]).reshape(4, 4).tolist()
                yield row


def dump_jsonl(folder: Path | str, stream) -> int:
    n = 0
    for row in iter_dump(folder):
        stream.write(json.dumps(row) + "\n")
        n += 1
    return n


def dump_csv(folder: Path | str, stream) -> int:
    """The same rows as CSV with a header; matrices as JSON text."""
    import csv

    w = None
    n = 0
    for row in iter_dump(folder):
        if w is None:
            w = csv.DictWriter(stream, fieldnames=list(row), lineterminator="\n")
            w.writeheader()
        w.writerow({k: json.dumps(v) if isinstance(v, list) else v for k, v in row.items()})
        n += 1
    return n
