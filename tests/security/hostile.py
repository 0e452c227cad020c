"""Hostile files built in the tests: a copy of the session's shards with one table rewritten by a "publisher" who
keeps index.json consistent (sizes and sha256 match, so only the checks on the content can refuse it), and the
peak memory of a fresh process that opens something."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pyarrow as pa


def copy_shards(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def table_path(folder: Path, shard: int = 0, kind: str = "cams") -> Path:
    idx = json.loads((folder / "index.json").read_text())
    return folder / idx["shards"][shard]["files"][kind]["file"]


def read_table(folder: Path, shard: int = 0, kind: str = "cams") -> pa.Table:
    with pa.memory_map(str(table_path(folder, shard, kind))) as f:
        return pa.ipc.open_file(f).read_all()


def republish(folder: Path, shard: int, kind: str, data: bytes, rows: int | None = None) -> None:
    """Put ``data`` in place of one table file and make index.json agree with it (size, sha256, rows)."""
    p = table_path(folder, shard, kind)
    p.write_bytes(data)
    idx = json.loads((folder / "index.json").read_text())
    rec = idx["shards"][shard]["files"][kind]
    rec["bytes"], rec["sha256"] = len(data), hashlib.sha256(data).hexdigest()
    if rows is not None:
        rec["rows"] = rows
    if kind == "cams" and "cams_meta" in idx:
        _resync_cams_meta(folder, idx)
    (folder / "index.json").write_text(json.dumps(idx))


def _resync_cams_meta(folder: Path, idx: dict) -> None:
    """The folder's cams_meta.arrow made again from its cams tables, as prep writes it (a consistent publisher ships
    the metadata of what it ships); dropped from the index where the new table cannot give it (another schema)."""
    from dataclasses import asdict

    from visionpad.prep.cams_meta import write_cams_meta

    import pyarrow.fs as pafs

    from visionpad.shards.verify import validate_file

    try:
        for sh in idx["shards"]:   # a table the readers' own checks refuse is not copied on: no metadata file then
            rec = sh["files"]["cams"]
            if validate_file(pafs.LocalFileSystem(), str(folder / rec["file"]), "cams", rec["bytes"]):
                raise ValueError(rec["file"])
        idx["cams_meta"] = asdict(write_cams_meta(folder, [sh["files"]["cams"]["file"] for sh in idx["shards"]]))
    except (pa.ArrowException, OSError, ValueError, KeyError):
        del idx["cams_meta"]
        (folder / "cams_meta.arrow").unlink(missing_ok=True)


def ship_cams_meta(folder: Path) -> None:
    """A metadata file made from the folder's cams tables as they are, listed in index.json: a publisher's,
    consistent with a table that the readers' checks refuse."""
    from dataclasses import asdict

    from visionpad.prep.cams_meta import write_cams_meta

    idx = json.loads((folder / "index.json").read_text())
    idx["cams_meta"] = asdict(write_cams_meta(folder, [sh["files"]["cams"]["file"] for sh in idx["shards"]]))
    (folder / "index.json").write_text(json.dumps(idx))


def drop_cams_meta(folder: Path) -> None:
    """The folder as written before cams_meta.arrow existed: its readers build the metadata from the cams tables."""
    idx = json.loads((folder / "index.json").read_text())
    idx.pop("cams_meta", None)
    (folder / "cams_meta.arrow").unlink(missing_ok=True)
    (folder / "index.json").write_text(json.dumps(idx))


def ipc_bytes(table: pa.Table, compression: str | None = None, max_chunksize: int | None = None) -> bytes:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_file(sink, table.schema, options=pa.ipc.IpcWriteOptions(compression=compression)) as w:
        w.write_table(table, max_chunksize=max_chunksize)
    return sink.getvalue().to_pybytes()


def rewrite(folder: Path, fn, shard: int = 0, kind: str = "cams", compression: str | None = None) -> None:
    """Replace a table by ``fn(table)`` (same schema, its metadata kept) and republish it."""
    t = read_table(folder, shard, kind)
    new = fn(t)
    new = new.replace_schema_metadata(t.schema.metadata)
    republish(folder, shard, kind, ipc_bytes(new, compression), new.num_rows)


def with_column(t: pa.Table, name: str, values) -> pa.Table:
    i = t.schema.get_field_index(name)
    return t.set_column(i, t.schema.field(i), pa.array(values, t.schema.field(i).type))


def peak_rss_mb(code: str, env: dict | None = None) -> tuple[float, str]:
    """(peak RSS in MB of a fresh Python process running ``code``, its last output line). The peak is the process's
    own high-water mark (Linux ``VmHWM``): ``resource``'s ``ru_maxrss`` keeps, across fork and exec, the peak of the
    parent that started it, which would hide what the child itself allocated; ``resource`` where /proc is absent."""
    script = textwrap.dedent(code) + textwrap.dedent("""
        import resource as _r
        try:
            _kb = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
        except OSError:
            _kb = _r.getrusage(_r.RUSAGE_SELF).ru_maxrss
        print("PEAK_KB", _kb)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    lines = out.stdout.strip().splitlines()
    peak = next(int(l.split()[1]) for l in lines if l.startswith("PEAK_KB")) / 1024
    said = [l for l in lines if not l.startswith("PEAK_KB")]
    return peak, (said[-1] if said else out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "")
