"""Write one shard (whole scenes) as two Arrow IPC files, atomically, hashing while writing.

Throughput matters (nuScenes trainval is ~1.4 M camera images), and on a warm page cache the
cost of a converter is not reading but touching fresh memory: building a 200 MB batch with
``from_pylist`` or holding one ``bytes`` object per JPEG page-faults every byte once more. So the
binary columns are streamed batch by batch through one reusable arena that files are read
straight into (``readinto``) and that Arrow wraps without a copy; the IPC writer then writes
those bytes to the file. Helper threads read the next batch ahead, hash what was written and
start the disk write-back, so the three overlap (file reads, hashlib and fsync release the GIL).
A batch is a fixed run of input records (rejected ones left out), so the bytes depend only on the
input, never on timing or the number of workers.
"""

from __future__ import annotations

import os
import pickle
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa

from visionpad.io_utils import create_tmp, fsync_dir
from visionpad.safe_files import SourceFiles, UnsafeFile
from visionpad.shards import schema

from . import jpeg
from .errors import PrepError
from . import hashing_sink
from .hashing_sink import Arena, HashingSink, will_need

ARENAS = 2                    # batches in flight: one written and hashed while the next is read (3 measured no faster)
WILLNEED_BATCHES = 3          # batches announced to the kernel ahead of the one being read
READ_THREADS = 8              # concurrent file reads: a cold disk needs queue depth (8 threads: 2.8x one)


_ARENAS: list = []


def _process_arenas() -> list:
    """The arenas of this process, kept across tables and shards: their memory stays mapped
    and warm (a fresh 16 MB buffer costs as much as reading 16 MB)."""
    if not _ARENAS:
        _ARENAS.extend(Arena() for _ in range(ARENAS))
    return _ARENAS  # each batch clears the arena it reads into


class _TableWriter:
    """One Arrow IPC file whose binary column is streamed through alternating arenas: one is
    read ahead on a thread while the other's batch is written and hashed. Atomic: temp file,
    fsync, rename, directory fsync."""

    def __init__(self, path: Path, sch: pa.Schema, blob: str, opener):
        self.path, self.sch, self.opener = path, sch, opener
        self.blob_idx = sch.get_field_index(blob)
        self.meta_sch = sch.remove(self.blob_idx)
        self.arenas = _process_arenas()
        self.marks = [0] * len(self.arenas)
        self.total_rows = 0
        self.fd, self.tmp = create_tmp(path)
        self.sink = HashingSink(self.fd)
        self.w = pa.ipc.new_file(pa.PythonFile(self.sink, mode="w"), sch,
                                 options=pa.ipc.IpcWriteOptions(compression=None))

    def _read_into(self, k: int, paths: list, pool: ThreadPoolExecutor) -> None:
        self.sink.wait_for(self.marks[k])  # the arena's previous batch is hashed: it may be overwritten
        self.arenas[k].clear()
        self.arenas[k].read_files(paths, pool, self.opener)

    def write_batches(self, batches, process) -> None:
        """``batches``: lists of (row, path or None). ``process(arena, batch)`` returns the meta rows
        kept and their blob column (an Array over the arena, or new bytes)."""
        batches = list(batches)
        if not batches:
            return
        n_ar = len(self.arenas)
        with ThreadPoolExecutor(1, thread_name_prefix="shard-ahead") as ex, \
                ThreadPoolExecutor(READ_THREADS, thread_name_prefix="shard-read") as pool:
            def read(j):
                if j + WILLNEED_BATCHES < len(batches):
                    will_need([p for _, p in batches[j + WILLNEED_BATCHES]])
                return ex.submit(self._read_into, j % n_ar, [p for _, p in batches[j]], pool)

            for j in range(1, min(WILLNEED_BATCHES, len(batches))):
                will_need([p for _, p in batches[j]])

            pending = [read(j) for j in range(min(n_ar - 1, len(batches)))]
            for i, batch in enumerate(batches):
                # batch i-1 is written, so its arena's mark is final: batch i+n_ar-1 may be read into it
                if i + n_ar - 1 < len(batches):
                    pending.append(read(i + n_ar - 1))
                pending.pop(0).result()
                k = i % n_ar
                rows, blob = process(self.arenas[k], batch)
                if rows:
                    try:
                        cols = list(pa.RecordBatch.from_pylist(rows, schema=self.meta_sch).columns)
                    except (pa.ArrowTypeError, pa.ArrowInvalid, TypeError, ValueError) as e:
                        # a value the dataroot's tables gave (any JSON may be in a stranger's table) that is not of
                        # its column's type
                        raise PrepError(f"{self.path.name}: a record of the dataroot's tables holds a value of "
                                        f"another type than its column ({str(e).splitlines()[0][:160]})") from None
                    cols.insert(self.blob_idx, blob)
                    self.w.write_batch(pa.RecordBatch.from_arrays(cols, schema=self.sch))
                    self.total_rows += len(rows)
                    del cols
                del blob
                self.marks[k] = self.sink.mark()

    def close(self) -> dict:
        self.w.close()
        digest = self.sink.finish()
        os.fsync(self.fd)
        os.close(self.fd)
        os.replace(self.tmp, self.path)
        fsync_dir(self.path.parent)
        return {"file": self.path.name, "rows": self.total_rows, "bytes": self.sink.n, "sha256": digest}

    def abort(self) -> None:
        try:
            self.sink.finish()
        except BaseException:
            pass
        os.close(self.fd)
        self.tmp.unlink(missing_ok=True)


def _write_table(path: Path, sch: pa.Schema, blob: str, batches: list, process, opener) -> dict:
    tw = _TableWriter(path, sch, blob, opener)
    try:
        tw.write_batches(batches, process)
        return tw.close()
    except BaseException:
        tw.abort()
        raise


def _chunks(items: list, n: int) -> list:
    return [items[i:i + n] for i in range(0, len(items), n)]


def _write_cams(path: Path, root: Path, job: dict, rejected: list) -> dict:
    size = job["image_size"]

    def process(arena: Arena, batch):
        """(rows kept, their JPEG column): the arena's bytes as they are, or, where a row is resized, a PNG or
        distorted, new JPEG bytes for every row of the batch."""
        rows, keep, new = [], [], []
        for i, (rec, _) in enumerate(batch):
            row = dict(rec)
            row.pop("distortion", None)
            with arena.view(i) as data:
                reason, kind = jpeg.check_image(data, rec["source_width"], rec["source_height"], job["check_decode"])
                dist = rec.get("distortion", ())
                if reason is None and (size is not None or kind == "png" or dist):
                    try:
                        b, K, (row["width"], row["height"]) = jpeg.convert(
                            data, np.asarray(rec["K"]).reshape(3, 3), size, dist)
                        row["K"] = K.reshape(-1).tolist()
                        new.append((len(rows), b))
                    except ValueError as e:
                        reason = str(e)
            if reason is not None:
                rejected.append({"token": rec["token"], "filename": rec["filename"], "scene": rec["scene_name"],
                                 "channel": rec["channel"], "reason": reason})
                continue
            rows.append(row)
            keep.append(i)
        blob = arena.array()
        if len(keep) != len(batch):
            blob = blob.take(pa.array(keep, type=pa.int64()))
        if new:
            data = blob.to_pylist()
            for j, b in new:
                data[j] = b
            blob = pa.array(data, type=pa.large_binary())
        return rows, blob

    recs = [(rec, root / rec["filename"]) for sc in job["scenes"] for rec in sc["cams"]]
    files = SourceFiles(root, job.get("follow_links", False))
    return _write_table(path, schema.CAM_SCHEMA, "jpeg", _chunks(recs, schema.CAM_BATCH_ROWS), process,
                        lambda p: hashing_sink.open_for_read(p, files, "camera image"))


def _occupancy(kf: dict, occ_files) -> tuple[bytes, list]:
    """(labels.npz bytes as stored, camera-visible voxels per label) of a key frame, checked by the reader
    that training uses; (b"", []) when the key frame has no labels. ``occ_files``: the Occ3D folder's
    ``SourceFiles`` (the file inside it, regular, its size checked before it is read)."""
    from visionpad.occupancy.labels import OccLabelError, class_counts, decode_labels

    if not kf.get("occ_file"):
        return b"", []
    data = _read_source(occ_files, kf["occ_file"], "occupancy labels")
    try:
        return data, class_counts(decode_labels(data, kf["occ_file"])).tolist()
    except OccLabelError as e:
        raise PrepError(str(e)) from None


def _map(kf: dict, job: dict) -> tuple[str, list, list]:
    """(location, planar frame [16], elements) of a key frame; ("", identity, []) without a map file for it."""
    from .map_vectors import patches_for, planar_pose

    info = job.get("maps", {}).get(kf.get("map_location", ""))
    if info is None or not kf.get("map_T_global_ref"):
        return "", np.eye(4).reshape(-1).tolist(), []
    P = planar_pose(np.asarray(kf["map_T_global_ref"]).reshape(4, 4))
    els = patches_for(job["dataroot"], kf["map_location"], info["sha256"]).elements(P, info["patch_half_m"])
    return kf["map_location"], P.reshape(-1).tolist(), els


KEYFRAME_INPUT_ONLY = ("lidar_filename", "lidar_extra", "occ_file", "occ_bytes")  # scan fields that are not columns
POINT_BYTES = 5 * 4   # x, y, z, intensity, ring as float32


def _merged_points(main, kf: dict, root: Path, files) -> bytes:
    """The key frame's first LiDAR sweep ``main`` (its bytes) with the other chosen LiDARs' sweeps appended, their
    x, y, z moved into the first LiDAR's frame (``scan._merged_sweeps``; intensity and ring kept as recorded)."""
    parts = [np.frombuffer(main, "<f4").reshape(-1, 5)]
    for e in kf["lidar_extra"]:
        data = _read_source(files, root / e["filename"], "lidar sweep")
        if len(data) % POINT_BYTES:
            raise PrepError(f"{e['filename']}: {len(data)} bytes is not a multiple of 5 float32 (x, y, z, intensity, "
                            "ring)")
        p = np.frombuffer(data, "<f4").reshape(-1, 5).copy()
        T = np.reshape(e["T_ref_sensor"], (4, 4))
        p[:, :3] = (p[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        parts.append(p)
    return np.concatenate(parts).astype("<f4").tobytes()


def _read_source(files, name: str, kind: str) -> bytes:
    try:
        return files.read_bytes(name, kind)
    except UnsafeFile as e:
        raise PrepError(str(e)) from None
    except OSError as e:
        raise PrepError(f"{name}: cannot read ({e.strerror})") from None


def _write_keyframes(path: Path, root: Path, job: dict) -> dict:
    labelled, mapped = [0], [0]

    def process(arena: Arena, batch):
        rows, merged = [], {}
        for i, (kf, _) in enumerate(batch):
            row = {k: v for k, v in kf.items() if k not in KEYFRAME_INPUT_ONLY}
            n = arena.size(i)
            if n % POINT_BYTES:
                raise PrepError(f"{kf['lidar_filename']}: {n} bytes is not a multiple of 5 float32 "
                                "(x, y, z, intensity, ring)")
            if kf.get("lidar_extra"):
                with arena.view(i) as data:
                    merged[i] = _merged_points(data, kf, root, files)
                n = len(merged[i])
            row["num_points"] = n // POINT_BYTES
            row["occ_labels"], row["occ_class_counts"] = _occupancy(kf, occ_files)
            labelled[0] += bool(row["occ_labels"])
            row["map_location"], row["map_T_global_ref"], row["map_elements"] = _map(kf, job)
            mapped[0] += bool(row["map_location"])
            rows.append(row)
        blob = arena.array()
        if merged:
            values = blob.to_pylist()
            for i, b in merged.items():
                values[i] = b
            blob = pa.array(values, type=pa.large_binary())
        return rows, blob

    kfs = [(kf, root / kf["lidar_filename"] if kf["lidar_filename"] else None)
           for sc in job["scenes"] for kf in sc["keyframes"]]
    files = SourceFiles(root, job.get("follow_links", False))
    occ_files = SourceFiles(job.get("occ_root") or root, job.get("follow_links", False))
    rec = _write_table(path, schema.KEYFRAME_SCHEMA, "points", _chunks(kfs, schema.KEYFRAME_BATCH_ROWS), process,
                       lambda p: hashing_sink.open_for_read(p, files, "lidar sweep"))
    return rec, labelled[0], mapped[0]


def write_shard(job: dict) -> dict:
    """Worker entry point. ``job``: name, out, dataroot, scenes (SceneRecords as dicts, or each one pickled: prep's
    driver hands them on as the bytes it spooled, ~4x smaller than the objects), options.

    Returns the shard's index entry and the rejected images. Deterministic: the bytes depend only
    on the job, never on the worker or the time.
    """
    # pickled by prep's own driver, which sends the job through pickle in any case (process pool, Ray)
    job = {**job, "scenes": [pickle.loads(s) if isinstance(s, bytes) else s for s in job["scenes"]]}
    out = Path(job["out"])
    root = Path(job["dataroot"])
    name = job["name"]
    rejected: list = []
    files = {
        "cams": _write_cams(out / f"{name}.cams.arrow", root, job, rejected),
    }
    files["keyframes"], labelled, mapped = _write_keyframes(out / f"{name}.keyframes.arrow", root, job)
    return {"name": name, "spec": job["spec"], "scenes": [s["token"] for s in job["scenes"]],
            "scene_names": [s["name"] for s in job["scenes"]], "files": files, "rejected": rejected,
            "occ_labelled": labelled, "map_keyframes": mapped}
