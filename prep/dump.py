"""Read-side helpers for ``visionpad shards info`` and ``visionpad shards dump``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from visionpad.prep.index import read_index

DUMP_COLUMNS = ["token", "scene_name", "channel", "timestamp_us", "is_key_frame", "prev_token", "next_token",
                "K", "T_ego_cam", "T_global_ego"]


def info_rows(folder: Path | str) -> tuple[dict, list[dict]]:
    idx = read_index(folder)
    rows = []
    for sh in idx["shards"]:
        rows.append({"shard": sh["name"], "scenes": len(sh["scenes"]), "images": sh["files"]["cams"]["rows"],
                     "keyframes": sh["files"]["keyframes"]["rows"],
                     "MB": round(sum(f["bytes"] for f in sh["files"].values()) / 2**20, 2)})
    return idx, rows


def iter_dump(folder: Path | str):
    """One dict per camera image (no JPEG bytes); matrices as nested lists."""
    folder = Path(folder)
    idx = read_index(folder)
    for sh in idx["shards"]:
        with pa.memory_map(str(folder / sh["files"]["cams"]["file"]), "r") as src:
            table = pa.ipc.open_file(src).read_all().select(DUMP_COLUMNS)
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
