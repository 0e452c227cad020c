"""``index.json``, typed: what prep writes last and every reader reads first.

One dataclass per record, written by :meth:`ShardIndex.to_json` (the key order of the file is the order of the
fields) and read back by :meth:`ShardIndex.from_json`, which checks every field's presence and type: an index
that is valid JSON but not a valid index is one :class:`ShardError` naming the field (``shards[0].name: expected a
string, got 3``), never a ``KeyError`` deep inside a reader.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, fields
from pathlib import Path

from visionpad.io_utils import atomic_write_json
from visionpad.safe_paths import UnsafeName, check_name
from visionpad.shards import store
from visionpad.shards.errors import ShardError
from visionpad.shards.schema import CAMS_META_NAME, SCHEMA_VERSION

INDEX_NAME = "index.json"
REJECTED_NAME = "rejected.jsonl"
OCC_MISSING_NAME = "occupancy_missing.jsonl"  # key frames without a labels.npz under --occ-root
MAP_MISSING_NAME = "map_missing.jsonl"        # key frames whose location has no maps/expansion/<location>.json
PIXEL_CENTRES = "opencv (integer coordinates are pixel centres)"
TABLES = ("cams", "keyframes")                # the two Arrow IPC files of every shard (``schema``)
SHARD_NAME = re.compile(r"shard-[0-9]{5,9}")  # the writer's names: shard-00000, its files shard-00000.cams.arrow
MAX_INDEX_BYTES = 16 << 20                    # trainval's index is ~50 KB; a collection 300x its size fits
# JSON values (commas, objects, arrays) an index may hold, counted on the bytes before they are parsed: json.loads
# makes a Python object of ~70 bytes from as little as 2 ("{}"), so the bytes cap alone would let a 16 MB file cost
# over 500 MB; 1 M values are ~70 MB at most (trainval's index holds ~4,000)
MAX_INDEX_VALUES = 1 << 20


class _Reader:
    """Typed access to one JSON object, each problem a ShardError naming ``where`` and the field's path."""

    def __init__(self, obj, where: str, path: str = ""):
        self.where, self.path = where, path
        if not isinstance(obj, dict):
            what = f"field {path}: expected an object" if path else "not a shard index (expected an object)"
            raise ShardError(f"{where}: {what}, got {_kind(obj)}")
        self.obj = obj

    def _get(self, key: str, types: tuple, what: str, optional: bool = False):
        name = f"{self.path}.{key}" if self.path else key
        if key not in self.obj:
            if optional:
                return None
            raise ShardError(f"{self.where}: field {name} is missing")
        v = self.obj[key]
        if v is None and optional:
            return None
        if isinstance(v, bool) and bool not in types or not isinstance(v, types):
            raise ShardError(f"{self.where}: field {name}: expected {what}, got {_kind(v)}")
        return v

    def str(self, key, optional=False) -> str | None:
        return self._get(key, (str,), "a string", optional)

    def number(self, key) -> float:
        return float(self._get(key, (int, float), "a number"))

    def int(self, key) -> int:
        v = self._get(key, (int,), "an integer >= 0")
        if v < 0:
            raise ShardError(f"{self.where}: field {self._name(key)}: expected an integer >= 0, got {v}")
        return v

    def strings(self, key) -> tuple[str, ...]:
        v = self._get(key, (list,), "a list of strings")
        for i, s in enumerate(v):
            if not isinstance(s, str):
                raise ShardError(f"{self.where}: field {self._name(key)}[{i}]: expected a string, got {_kind(s)}")
        return tuple(v)

    def object(self, key, optional=False) -> "_Reader | None":
        v = self._get(key, (dict,), "an object", optional)
        return None if v is None else _Reader(v, self.where, self._name(key))

    def objects(self, key) -> list["_Reader"]:
        v = self._get(key, (list,), "a list of objects")
        return [_Reader(x, self.where, f"{self._name(key)}[{i}]") for i, x in enumerate(v)]

    def _name(self, key):
        return f"{self.path}.{key}" if self.path else key


def _kind(v) -> str:
    return "null" if v is None else f"{type(v).__name__} {v!r:.40}"


@dataclass(frozen=True)
class FileRecord:
    """One Arrow IPC file of a shard: its name (relative to the folder), rows, size and sha256."""

    file: str
    rows: int
    bytes: int
    sha256: str

    @classmethod
    def read(cls, r: _Reader) -> "FileRecord":
        sha = r.str("sha256")
        if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
            raise ShardError(f"{r.where}: field {r.path}.sha256: expected 64 lowercase hex digits, got {sha!r:.70}")
        return cls(r.str("file"), r.int("rows"), r.int("bytes"), sha)


@dataclass(frozen=True)
class ShardRecord:
    """Whole scenes in two tables (``TABLES``)."""

    name: str
    scenes: tuple[str, ...]        # scene tokens
    scene_names: tuple[str, ...]
    files: dict                    # table ("cams" | "keyframes") -> FileRecord
    source: int = 0                # the position in the index's ``sources`` of the dataroot its scenes come from

    @classmethod
    def read(cls, r: _Reader) -> "ShardRecord":
        name, scenes, scene_names = r.str("name"), r.strings("scenes"), r.strings("scene_names")
        if not SHARD_NAME.fullmatch(name):
            raise ShardError(f"{r.where}: field {r.path}.name: expected the writer's shard-NNNNN, got {name!r:.80}")
        try:
            for field, values in (("scenes", scenes), ("scene_names", scene_names)):
                for i, v in enumerate(values):
                    check_name(v, f"{r.where}: field {r.path}.{field}[{i}]")
        except UnsafeName as e:
            raise ShardError(str(e)) from None
        files = r.object("files")
        records = {t: FileRecord.read(files.object(t)) for t in TABLES}
        for t, f in records.items():  # a file name is never a path: it cannot leave the shard folder
            if f.file != f"{name}.{t}.arrow":
                raise ShardError(f"{r.where}: field {r.path}.files.{t}.file: expected {name}.{t}.arrow, got "
                                 f"{f.file!r:.80}")
        src = r._get("source", (int,), "an integer >= 0", optional=True) or 0
        if src < 0:
            raise ShardError(f"{r.where}: field {r.path}.source: expected an integer >= 0, got {src}")
        return cls(name, scenes, scene_names, records, src)

    def nbytes(self) -> int:
        return sum(f.bytes for f in self.files.values())


@dataclass(frozen=True)
class Source:
    """The nuScenes dataroot the shards were prepared from (``evaluate`` reads its tables through the devkit), named
    by the fingerprint of its tables (``shards.dataroots``); ``dataroot`` is a path only in indexes written before
    the fingerprint (this toolkit writes "" there: a published folder names no local path). ``splits``: the
    dataroot's own ``<version>/splits.json`` (scene names per split) when it has one."""

    dataroot: str
    version: str
    split: str | None
    dataroot_id: str = ""
    splits: dict | None = None

    @classmethod
    def read(cls, r: _Reader) -> "Source":
        dataroot = r.str("dataroot")
        # an index names its dataroot one way: by a path (written before the fingerprint) or by the fingerprint,
        # then with the recorded splits beside it (null when the dataroot has none)
        new_form = dataroot == "" or "dataroot_id" in r.obj
        dataroot_id = r.str("dataroot_id", optional=not new_form) or ""
        if new_form and "splits" not in r.obj:
            raise ShardError(f"{r.where}: field {r._name('splits')} is missing")
        splits = r.object("splits", optional=True)
        if splits is not None:
            splits = {k: splits.strings(k) for k in splits.obj}
        return cls(dataroot, r.str("version"), r.str("split", optional=True), dataroot_id, splits)

    def local_dataroot(self, given: str | None = None) -> str | None:
        """This machine's copy of the dataroot (``given``, checked; else the one prep recorded here; else the path an
        earlier index recorded, when it exists); None when it is not known here."""
        from visionpad.shards.dataroots import locate

        if self.dataroot_id or given is not None:
            found = locate(self.dataroot_id, self.version, given)
            if found is not None:
                return found
        return self.dataroot if self.dataroot and (Path(self.dataroot) / self.version).is_dir() else None


@dataclass(frozen=True)
class OccupancyInfo:
    """Occ3D labels carried into the key-frame tables (``prep --occ-root``)."""

    format: str
    root: str
    labelled_keyframes: int
    missing_keyframes: int

    @classmethod
    def read(cls, r: _Reader) -> "OccupancyInfo":
        return cls(r.str("format"), r.str("root"), r.int("labelled_keyframes"), r.int("missing_keyframes"))


@dataclass(frozen=True)
class MapInfo:
    """The map expansion carried into the key-frame tables (``prep`` reads it when the dataroot has it)."""

    format: str
    patch_half_m: float                # the square BEV patch stored around each key frame
    locations: tuple[str, ...]         # the map files read (maps/expansion/<location>.json) ...
    sha256: tuple[str, ...]            # ... and their sha256
    missing: tuple[str, ...]           # the files expected but absent (their key frames carry no map)
    labelled_keyframes: int
    missing_keyframes: int
    contour: str | None = None         # how the contour layer was built (map.classes.CONTOUR_RULE); None: earlier

    @classmethod
    def read(cls, r: _Reader) -> "MapInfo":
        return cls(r.str("format"), r.number("patch_half_m"), r.strings("locations"), r.strings("sha256"),
                   r.strings("missing"), r.int("labelled_keyframes"), r.int("missing_keyframes"),
                   r.str("contour", optional=True))


@dataclass(frozen=True)
class ShardIndex:
    source: Source
    options: dict                  # the prep options that shaped the bytes (informational)
    num_scenes: int
    num_images: int
    num_keyframes: int
    num_rejected: int
    occupancy: OccupancyInfo | None
    shards: tuple[ShardRecord, ...]
    map: MapInfo | None = None
    schema_version: str = SCHEMA_VERSION
    pixel_centre_convention: str = PIXEL_CENTRES
    # prepared from several dataroots: each one (``source`` is then the first); a shard's ``source`` is its position.
    # Empty for one dataroot, whose index is written as before
    sources: tuple = ()
    # cams_meta.arrow (``schema``): every cams table's metadata columns in one file; None in folders written before it
    cams_meta: FileRecord | None = None
    # the order of index.json's keys
    KEY_ORDER = ("schema_version", "source", "options", "pixel_centre_convention", "num_scenes", "num_images",
                 "num_keyframes", "num_rejected", "occupancy", "map", "shards")

    def to_json(self) -> dict:
        def plain(v):
            if isinstance(v, tuple):
                return [plain(x) for x in v]
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            if hasattr(v, "__dataclass_fields__"):
                return {f.name: plain(getattr(v, f.name)) for f in fields(v)}
            return v
        out = {k: plain(getattr(self, k)) for k in self.KEY_ORDER}
        if self.cams_meta is not None:
            out["cams_meta"] = plain(self.cams_meta)
        if self.sources:
            out["sources"] = plain(self.sources)
        else:  # one dataroot: the index as before
            for sh in out["shards"]:
                del sh["source"]
        return out

    @classmethod
    def from_json(cls, obj, where: str) -> "ShardIndex":
        r = _Reader(obj, where)
        if "shards" not in obj:
            raise ShardError(f"{where}: not a shard index (no 'shards' list)")
        version = r._get("schema_version", (str,), "a string")
        if version != SCHEMA_VERSION:
            raise ShardError(f"{where}: schema_version {version!r}, this toolkit reads {SCHEMA_VERSION!r} "
                             "(run visionpad prep again to convert the dataroot)")
        shards = tuple(ShardRecord.read(s) for s in r.objects("shards"))
        occ = r.object("occupancy", optional=True)
        mp = r.object("map", optional=True)
        sources = tuple(Source.read(x) for x in r.objects("sources")) if "sources" in obj else ()
        for i, sh in enumerate(shards):
            if sh.source >= max(1, len(sources)):
                raise ShardError(f"{where}: field shards[{i}].source: {sh.source} names no entry of sources "
                                 f"({len(sources)})")
        cams_meta = None
        if "cams_meta" in obj:
            cams_meta = FileRecord.read(r.object("cams_meta"))
            if cams_meta.file != CAMS_META_NAME:  # a name, never a path
                raise ShardError(f"{where}: field cams_meta.file: expected {CAMS_META_NAME}, got {cams_meta.file!r:.80}")
            rows = sum(sh.files["cams"].rows for sh in shards)
            if cams_meta.rows != rows:
                raise ShardError(f"{where}: field cams_meta.rows: {cams_meta.rows}, the shards' cams tables hold {rows}")
        return cls(source=Source.read(r.object("source")), options=dict(r.object("options").obj), sources=sources,
                   cams_meta=cams_meta,
                   num_scenes=r.int("num_scenes"), num_images=r.int("num_images"),
                   num_keyframes=r.int("num_keyframes"), num_rejected=r.int("num_rejected"),
                   occupancy=OccupancyInfo.read(occ) if occ else None, shards=shards,
                   map=MapInfo.read(mp) if mp else None,
                   pixel_centre_convention=r.str("pixel_centre_convention"))

    def all_sources(self) -> tuple:
        """Every dataroot the shards come from (one, unless prep was given several)."""
        return self.sources or (self.source,)

    def source_of(self, scene_names, what: str) -> "Source":
        """The one dataroot the scenes ``scene_names`` come from; ShardError naming ``what`` when they span several
        (what reads one dataroot's tables, as the devkit's evaluation, needs one)."""
        if not self.sources:
            return self.source
        wanted = set(scene_names)
        used = sorted({sh.source for sh in self.shards if wanted & set(sh.scene_names)})
        if len(used) > 1:
            names = ", ".join(f"{self.sources[i].version} {self.sources[i].dataroot_id}" for i in used)
            raise ShardError(f"{what} reads one dataroot's tables, and these scenes come from {len(used)} of the shards' "
                             f"dataroots ({names}): choose a split of one")
        return self.sources[used[0] if used else 0]

    def files(self):
        """Every (shard position, table, FileRecord), then (-1, "cams_meta", its FileRecord) when the folder has it."""
        return ([(i, t, f) for i, sh in enumerate(self.shards) for t, f in sh.files.items()]
                + ([(-1, "cams_meta", self.cams_meta)] if self.cams_meta is not None else []))

    @property
    def fingerprint(self) -> str:
        """16 hex digits of the sha256 over every file's sha256: what a run's loader state and a model card name."""
        return hashlib.sha256(json.dumps([[f.sha256 for f in sh.files.values()] for sh in self.shards]).encode()
                              ).hexdigest()[:16]


def read_index(folder: Path | str) -> ShardIndex:
    """The checked index of a shard folder or URI (``s3://...``)."""
    fs, root, _ = store.filesystem(folder)
    p = f"{root}/{INDEX_NAME}"
    try:
        text = store.read_bytes(fs, p, max_bytes=MAX_INDEX_BYTES)
    except OSError as e:
        raise store.remote_error(p, e) from None
    except ValueError as e:  # larger than MAX_INDEX_BYTES
        raise ShardError(f"{p}: {e}") from None
    if text is None:
        raise ShardError(f"{p}: no index.json (not a shard folder, or prep did not finish)")
    values = text.count(b",") + text.count(b"{") + text.count(b"[")
    if values > MAX_INDEX_VALUES:
        raise ShardError(f"{p}: {values} JSON values, more than a shard index holds ({MAX_INDEX_VALUES}): refused "
                         "before parsing it")
    try:
        obj = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ShardError(f"{p}: not valid JSON ({e})") from None
    except RecursionError:
        raise ShardError(f"{p}: not a shard index (JSON nested too deeply to read)") from None
    return ShardIndex.from_json(obj, p)


def write_index(folder: Path, index: ShardIndex) -> None:
    """Write ``folder/index.json`` atomically: the last file prep writes."""
    atomic_write_json(Path(folder) / INDEX_NAME, index.to_json())

