"""The shards' camera metadata (``CameraMeta``): built once per machine, then memory-mapped by every process.

Every rank and every loader worker needs the per-image metadata of the whole dataset (tokens, chains, poses) to
build and walk its samples. Built from the Arrow tables it costs seconds and ~1 KB per image in each process
(~1 GB at nuScenes-trainval's 1.2 M camera images); so the first process on a machine builds it under a file lock
and writes it to ``$VISIONPAD_CACHE/meta/<fingerprint>-v<META_VERSION>/`` (one ``.npy`` per field, temp folder +
rename: whole or absent), and every process, the first included, memory-maps those files read-only. The pages are
the operating system's file cache: shared by all ranks and workers of the machine instead of copied into each, and
a rank that starts while another builds waits for it rather than building again. A spawned worker reopens the
files (``__reduce__``) instead of receiving a pickled copy.

The fingerprint names the exact shard files (their sha256, in index order), so a re-prepared folder gets a new
cache entry; one that cannot be written (a read-only home) falls back to this process's own copy, with a notice.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from visionpad.io_utils import cache_root, check_private, fsync_dir, open_lock, private_dir
from visionpad.safe_paths import NAME_PATTERN
from visionpad.shards.errors import ShardError
from visionpad.shards.schema import CAMS_META_COLUMNS

from . import sampling

logger = logging.getLogger(__name__)
META_VERSION = 1   # of the cached layout below; a new version is a new folder (old ones are simply unused)
NAME_COLUMNS = ("token", "scene_token", "scene_name", "sample_token", "channel")
# links to the same camera's neighbours: a name, or "" at a scene's ends (an unchecked one would become a
# fixed-width array of rows x its length when the links are resolved)
LINK_COLUMNS = ("prev_token", "next_token")
META_COLUMNS = list(CAMS_META_COLUMNS)


@dataclass
class CameraMeta:
    """Per camera image, concatenated over shards (global row ids R); numpy arrays (fixed-width strings, no Python
    objects), memory-mapped read-only when they come from the cache."""

    shard: np.ndarray         # [R] int32
    row: np.ndarray           # [R] int64 row within its shard
    token: np.ndarray         # [R] str
    scene: np.ndarray         # [R] str (token)
    scene_name: np.ndarray    # [R] str
    sample: np.ndarray        # [R] str
    channel: np.ndarray       # [R] str
    timestamp_us: np.ndarray  # [R] int64
    is_key_frame: np.ndarray  # [R] bool
    prev_row: np.ndarray      # [R] int64 row of the same camera's prev image, -1 none (sampling.chain_links)
    next_row: np.ndarray      # [R] int64
    K: np.ndarray             # [R, 3, 3] float64
    T_ego_cam: np.ndarray     # [R, 4, 4] float64
    T_global_ego: np.ndarray  # [R, 4, 4] float64
    width: np.ndarray         # [R] int32, of the stored JPEG
    height: np.ndarray        # [R] int32
    folder: str | None = None  # the cache folder it is mapped from (None: this process's own copy)

    def __len__(self):
        return len(self.token)

    def __reduce__(self):
        if self.folder is not None:  # a spawned worker maps the same files instead of unpickling a copy
            return (load, (Path(self.folder),))
        return (CameraMeta, tuple(getattr(self, f.name) for f in fields(self)))


ARRAYS = [f.name for f in fields(CameraMeta) if f.name != "folder"]


def check_names(t: pa.Table, where: str) -> None:
    """ShardError unless every value of the name columns is a safe name (``safe_paths.NAME_PATTERN``): tokens,
    channels and scene names become file names of renders, pictures and caches."""
    for c in (*NAME_COLUMNS, *LINK_COLUMNS):
        col = t.column(c)
        ok = pc.match_substring_regex(col, f"^{NAME_PATTERN}$" if c in NAME_COLUMNS else f"^({NAME_PATTERN})?$")
        if not pc.all(ok).as_py():
            bad = col.filter(pc.invert(ok))[0].as_py()
            raise ShardError(f"{where}: column {c}: {bad!r:.80} is not a name: a path separator, a leading '.', NUL, a "
                             "control character or more than 128 characters (it could name a path outside its folder): refused")


def build(tables) -> CameraMeta:
    """From the shards' metadata columns (``tables``: one pa.Table per shard, in index order: its cams table, or its
    record batch of cams_meta.arrow)."""
    cols = {c: [] for c in META_COLUMNS}
    shard_ids, rows = [], []
    for i, t in enumerate(tables):
        t = t.select(META_COLUMNS)
        check_names(t, f"shard {i} cams table")
        for c in META_COLUMNS:
            cols[c].append(t.column(c).combine_chunks())
        shard_ids.append(np.full(t.num_rows, i, np.int32))
        rows.append(np.arange(t.num_rows, dtype=np.int64))

    def s(c):
        return np.asarray(pa.concat_arrays(cols[c]).to_numpy(zero_copy_only=False).astype(str))

    def m(c, k):
        return pa.concat_arrays(cols[c]).flatten().to_numpy().reshape(-1, k, k).astype(np.float64)

    token = s("token")
    prev_row, next_row = sampling.chain_links(token, s("prev_token"), s("next_token"))
    return CameraMeta(np.concatenate(shard_ids), np.concatenate(rows), token, s("scene_token"), s("scene_name"),
                      s("sample_token"), s("channel"), pa.concat_arrays(cols["timestamp_us"]).to_numpy(),
                      pa.concat_arrays(cols["is_key_frame"]).to_numpy(zero_copy_only=False), prev_row, next_row,
                      m("K", 3), m("T_ego_cam", 4), m("T_global_ego", 4),
                      pa.concat_arrays(cols["width"]).to_numpy(), pa.concat_arrays(cols["height"]).to_numpy())


COMPARED = ("token", "scene", "scene_name", "sample", "channel", "timestamp_us", "is_key_frame", "K", "T_ego_cam",
            "T_global_ego", "width", "height")


def check_shard(meta: CameraMeta, shard: int, reader, where: str) -> None:
    """ShardError unless ``meta``'s rows of ``shard`` are what ``reader`` (the hashed file) holds: the metadata may
    have been read from that file before it was hashed (``datasets.source``, first-read verification) or come from
    the machine's cache. A mismatch also removes the cache entry, so the next start reads it again."""
    sub = build([reader.read_all()])
    lo, hi = (int(x) for x in np.searchsorted(meta.shard, [shard, shard + 1]))
    differs = [a for a in COMPARED if not np.array_equal(getattr(meta, a)[lo:hi], getattr(sub, a))]
    for a in ("prev_row", "next_row"):   # links inside the shard (scenes are whole in one shard)
        local = np.where(getattr(meta, a)[lo:hi] >= 0, getattr(meta, a)[lo:hi] - lo, -1)
        if not np.array_equal(local, getattr(sub, a)):
            differs.append(a)
    if differs:
        if meta.folder:
            shutil.rmtree(meta.folder, ignore_errors=True)
        raise ShardError(f"{where}: its {', '.join(differs)} differ from the metadata read when the dataset started "
                         "(the file changed since): start again")


def load(folder: Path) -> CameraMeta:
    """The cached metadata in ``folder``, memory-mapped read-only."""
    return CameraMeta(**{a: np.load(folder / f"{a}.npy", mmap_mode="r") for a in ARRAYS}, folder=str(folder))


def _save(meta: CameraMeta, folder: Path) -> None:
    """Write ``folder`` whole or not at all (a temp folder beside it, fsynced, renamed)."""
    tmp = folder.with_name(f".{folder.name}.tmp.{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(mode=0o700)  # this user's only, whatever the umask: an entry others could write is refused
    try:
        for a in ARRAYS:
            with open(tmp / f"{a}.npy", "wb") as f:
                np.save(f, np.ascontiguousarray(getattr(meta, a)), allow_pickle=False)
                f.flush()
                os.fsync(f.fileno())
        fsync_dir(tmp)
        os.replace(tmp, folder)
        fsync_dir(folder.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _usable(folder: Path, rows: int) -> CameraMeta | None:
    if folder.exists() or folder.is_symlink():
        check_private(folder, "metadata cache entry")
    try:
        meta = load(folder)
    except (OSError, ValueError):  # absent, truncated or not an .npy: built again
        return None
    if any(len(getattr(meta, a)) != rows for a in ARRAYS):
        return None
    return meta


def shared(fingerprint: str, rows: int, readers, prepare=lambda: None) -> tuple[CameraMeta, bool]:
    """(metadata, whether this process built it) for the shards of ``fingerprint`` holding ``rows`` images.

    ``readers()`` gives the shards' metadata tables (only called to build); ``prepare()`` runs under the machine-wide
    lock before the metadata is read or built (the source verifies its files there, so that concurrent ranks hash
    each file once, not once each)."""
    root = cache_root() / "meta"
    folder = root / f"{fingerprint}-v{META_VERSION}"
    try:
        private_dir(root, "metadata cache")  # metadata planted there by someone else would be believed
        lock = os.fdopen(open_lock(root / f"{folder.name}.lock"), "a+")
    except OSError as e:
        logger.warning("metadata cache %s is not writable (%s): each process builds its own copy", root, e)
        prepare()
        return build(readers()), True
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        prepare()
        meta = _usable(folder, rows)
        if meta is not None:
            return meta, False
        meta = build(readers())
        try:
            shutil.rmtree(folder, ignore_errors=True)
            _save(meta, folder)
        except OSError as e:
            logger.warning("could not write the metadata cache %s (%s): this process keeps its own copy", folder, e)
            return meta, True
        return load(folder), True
