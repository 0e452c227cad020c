"""Write one shard (whole scenes) as two Arrow IPC files, atomically, hashing while writing."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pyarrow as pa

from visionpad.io_utils import fsync_dir, tmp_path_for
from visionpad.prep import jpeg, schema


class _HashingFile:
    """File-like sink that hashes what it writes, so a shard is hashed without a second read."""

    def __init__(self, f):
        self.f = f
        self.h = hashlib.sha256()
        self.n = 0
        self.closed = False

    def write(self, b):
        mv = memoryview(b)
        self.h.update(mv)
        self.n += mv.nbytes
        return self.f.write(mv)

    def flush(self):
        self.f.flush()

    def tell(self):
        return self.n

    def close(self):
        self.closed = True

    def writable(self):
        return True


def _write_table(path: Path, sch: pa.Schema, rows: list[dict], batch_rows: int) -> dict:
    tmp = tmp_path_for(path)
    with open(tmp, "wb") as f:
        hf = _HashingFile(f)
        sink = pa.PythonFile(hf, mode="w")
        with pa.ipc.new_file(sink, sch, options=pa.ipc.IpcWriteOptions(compression=None)) as w:
            for i in range(0, len(rows), batch_rows):
                w.write_batch(pa.RecordBatch.from_pylist(rows[i:i + batch_rows], schema=sch))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)
    return {"file": path.name, "rows": len(rows), "bytes": hf.n, "sha256": hf.h.hexdigest()}


def write_shard(job: dict) -> dict:
    """Worker entry point. ``job``: name, out, dataroot, scenes (SceneRecords as dicts), options.

    Returns the shard's index entry and the rejected images. Deterministic: the bytes depend only
    on the job, never on the worker or the time.
    """
    out = Path(job["out"])
    root = Path(job["dataroot"])
    size = job["image_size"]
    rejected, cam_rows, kf_rows = [], [], []
    for sc in job["scenes"]:
        for rec in sc["cams"]:
            data = (root / rec["filename"]).read_bytes()
            reason = jpeg.check_jpeg(data, rec["source_width"], rec["source_height"], job["check_decode"])
            row = dict(rec)
            if reason is None and size is not None:
                try:
                    data, K = jpeg.resize_jpeg(data, np.asarray(rec["K"]).reshape(3, 3), size[0], size[1])
                    row["K"] = K.reshape(-1).tolist()
                    row["width"], row["height"] = size
                except ValueError as e:
                    reason = str(e)
            if reason is not None:
                rejected.append({"token": rec["token"], "filename": rec["filename"], "scene": rec["scene_name"],
                                 "channel": rec["channel"], "reason": reason})
                continue
            row["jpeg"] = data
            cam_rows.append(row)
        for kf in sc["keyframes"]:
            row = {k: v for k, v in kf.items() if k != "lidar_filename"}
            if kf["lidar_filename"]:
                raw = (root / kf["lidar_filename"]).read_bytes()
                if len(raw) % (5 * 4):
                    raise ValueError(f"{kf['lidar_filename']}: {len(raw)} bytes is not a multiple of 5 float32 (x,y,z,i,ring)")
                row["points"], row["num_points"] = raw, len(raw) // 20
            else:
                row["points"], row["num_points"] = b"", 0
            kf_rows.append(row)
    name = job["name"]
    files = {
        "cams": _write_table(out / f"{name}.cams.arrow", schema.CAM_SCHEMA, cam_rows, schema.CAM_BATCH_ROWS),
        "keyframes": _write_table(out / f"{name}.keyframes.arrow", schema.KEYFRAME_SCHEMA, kf_rows,
                                  schema.KEYFRAME_BATCH_ROWS),
    }
    return {"name": name, "spec": job["spec"], "scenes": [s["token"] for s in job["scenes"]],
            "scene_names": [s["name"] for s in job["scenes"]], "files": files, "rejected": rejected}
