"""Orchestration of ``visionpad prep``: scan -> preflight -> plan -> write shards -> index last."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pickle
import shutil
import tempfile
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from visionpad.io_utils import (UnsafeCache, atomic_write_bytes, atomic_write_json, private_dir, remove_stale_tmp,
                                sha256_file)
from visionpad.safe_files import SourceFiles, UnsafeFile
from visionpad.safe_paths import redact
from visionpad.shards import dataroots, schema, store
from visionpad.shards.errors import ShardError, SplitError
from visionpad.shards.splits import read_splits_file
from visionpad.map.classes import CONTOUR_RULE
from visionpad.shards.index import (MAP_MISSING_NAME, OCC_MISSING_NAME, REJECTED_NAME, FileRecord, MapInfo,
                                    OccupancyInfo, ShardIndex, ShardRecord, Source, write_index)

from .cams_meta import write_cams_meta
from .errors import PrepError
from .map_vectors import MAP_PATCH_HALF_M, map_file
from .publish import default_staging, publish
from .scan import load_nuscenes, scan
from .shard_writer import write_shard

logger = logging.getLogger(__name__)
PREFLIGHT_SHOW = 5


@dataclass
class PrepOptions:
    dataroot: str
    out: str
    version: str = "v1.0-mini"
    split: str | None = None
    workers: int = 1
    image_size: tuple[int, int] | None = None   # None = original bytes passed through
    shard_size_mb: float = 512.0                # whole scenes are grouped until a shard reaches this ...
    shard_max_images: int = 20_000              # ... or this many images: bounds the records that the driver and a
                                                # task hold (~3 KB each); real 1600x900 JPEGs reach 512 MB first
    strict: bool = False                        # a rejected image, or a location without its map expansion file,
                                                # fails the run instead of being listed
    check_decode: bool = False                  # fully decode every JPEG (slower; finds entropy corruption)
    occ_root: str | None = None                 # Occ3D gts folder (<scene>/<sample_token>/labels.npz) to carry in
    staging: str | None = None                  # local folder a remote --out is written in first (default: cache)
    executor: str = "local"                     # local (this machine's process pool, --workers) | ray (Ray tasks)
    ray_address: str | None = None              # executor=ray: the cluster to join (None: RAY_ADDRESS, else a local one)
    cameras: tuple | None = None                # camera channels taken (None: every camera sensor of the tables)
    follow_links: bool = False                  # follow symbolic links out of the dataroot (its folders on other disks)
    lidar: str | None = None                    # the LiDAR channel(s) of every key frame, "A" or "A,B" (merged into A's
                                                # frame); None: LIDAR_TOP, else the only one
    dataroots: tuple = ()                       # more dataroots, "PATH" (--version) or "PATH:VERSION", into the same shards
    collection: str | None = None               # a folder of datasets found by layout (prep_sources), into the same shards


def _root_and_version(text: str, default_version: str) -> tuple[Path, str]:
    """``PATH`` (with ``default_version``) or ``PATH:VERSION`` (a version is a name: no separator in it)."""
    head, sep, tail = str(text).rpartition(":")
    if sep and head and tail and "/" not in tail and not Path(text).exists():
        return Path(head).resolve(), tail
    return Path(text).resolve(), default_version


def find_datasets(root: Path) -> list[tuple[Path, str]]:
    """The datasets under a collection folder, by layout, in path order: a folder ``D`` with ``D/annotation/scene.json``
    is the dataroot ``D`` of version ``annotation`` (TIER IV's T4: ``<dataset_id>/<version>/annotation``); a folder
    ``D`` with ``D/V/scene.json`` is the dataroot ``D`` of version ``V`` (nuScenes' layout). Searched three levels
    deep; a dataset's own folders are not searched further."""
    found = []

    def walk(d: Path, depth: int):
        versions = sorted(v.name for v in d.iterdir() if v.is_dir() and not v.is_symlink() and
                          (v / "scene.json").is_file())
        if versions:
            found.extend((d.resolve(), v) for v in versions)
            return
        if depth < 3:
            for c in sorted(x for x in d.iterdir() if x.is_dir() and not x.is_symlink()):
                walk(c, depth + 1)

    if not root.is_dir():
        raise PrepError(f"--collection {str(root)!r} is not a directory")
    walk(root, 0)
    if not found:
        raise PrepError(f"--collection {str(root)!r}: no dataset found (a folder with <version>/scene.json, or "
                        "<dataset>/<version>/annotation/scene.json), three levels deep")
    return found


def prep_sources(opt: "PrepOptions") -> list[tuple[Path, str]]:
    """Every (dataroot, version) prep converts into the one shard folder: ``dataroot``, then ``dataroots``, then the
    datasets found under ``collection``; the same one twice is an error."""
    out = ([_root_and_version(opt.dataroot, opt.version)] if opt.dataroot else [])
    out += [_root_and_version(d, opt.version) for d in opt.dataroots]
    if opt.collection:
        out += find_datasets(Path(opt.collection))
    if not out:
        raise PrepError("no dataroot: give --dataroot (repeatable) or --collection")
    seen = set()
    for root, version in out:
        if (root, version) in seen:
            raise PrepError(f"dataroot {root} version {version} given twice: each dataset is prepared once")
        seen.add((root, version))
    return out


def parse_image_size(s: str) -> tuple[int, int] | None:
    if s == "original":
        return None
    try:
        w, h = (int(x) for x in s.lower().split("x"))
        assert w > 0 and h > 0
    except (ValueError, AssertionError):
        raise PrepError(f"--image-size must be 'original' or WxH like 800x450, got {s!r}") from None
    return w, h


def resolve_occ_root(occ_root: str) -> Path:
    """The folder that holds ``<scene_name>/<sample_token>/labels.npz``: ``occ_root`` or its ``gts/``."""
    root = Path(occ_root).resolve()
    if not root.is_dir():
        raise PrepError(f"--occ-root {occ_root!r} is not a directory")
    return root / "gts" if (root / "gts").is_dir() else root


def _attach_occupancy(scenes, occ_root: Path) -> list[dict]:
    """Point every key frame at its labels.npz (path and size, so a changed file re-writes its shard);
    returns the key frames that have none."""
    from visionpad.occupancy.labels import labels_path

    missing = []
    for sc in scenes:
        for kf in sc.keyframes:
            p = labels_path(occ_root, sc.name, kf["sample_token"])
            if p.is_file():
                kf["occ_file"], kf["occ_bytes"] = str(p), p.stat().st_size
            else:
                kf["occ_file"], kf["occ_bytes"] = "", 0
                # relative to --occ-root: the shard folder names no local path
                missing.append({"sample_token": kf["sample_token"], "scene": sc.name,
                                "expected": str(p.relative_to(occ_root))})
    return missing


class _MapFiles:
    """The map expansion file of each location, looked up and hashed once: {"file", "sha256", "patch_half_m"}, None
    where the dataroot has none."""

    def __init__(self, dataroot: Path, follow_links: bool = False):
        self.dataroot, self.found = dataroot, {}
        self.files = SourceFiles(dataroot, follow_links)

    def __call__(self, location: str) -> dict | None:
        if location not in self.found:
            p = map_file(self.dataroot, location)
            self.found[location] = None
            if os.path.lexists(p):
                try:  # inside the dataroot, a regular file, at most MAX_BYTES["map expansion"]: before it is parsed
                    f, _ = self.files.open(p, "map expansion")
                except UnsafeFile as e:
                    raise PrepError(str(e)) from None
                with f:
                    digest = hashlib.file_digest(f, "sha256").hexdigest()
                self.found[location] = {"file": str(p), "sha256": digest, "patch_half_m": MAP_PATCH_HALF_M}
        return self.found[location]

    def present(self) -> dict:
        return {loc: m for loc, m in sorted(self.found.items()) if m is not None}


def _map_missing(sc, maps: _MapFiles, dataroot: Path) -> list[dict]:
    """The key frames of a scene whose location has no map expansion file (relative to the dataroot, as the map is)."""
    return [{"sample_token": kf["sample_token"], "scene": sc.name,
             "expected": str(map_file(dataroot, kf["map_location"]).relative_to(dataroot))}
            for kf in sc.keyframes if maps(kf["map_location"]) is None]


@dataclass
class _Scanned:
    """What the survey keeps of one scene: where its records lie in the spool, its source bytes, images, key frames."""
    offset: int
    length: int
    nbytes: int
    images: int
    keyframes: int
    name: str = ""
    token: str = ""


@dataclass
class _Survey:
    scenes: list          # _Scanned, in scan order
    spool: object         # the scenes' records pickled one after another (an unlinked temp file: gone on any exit)
    occ_missing: list     # key frames without Occ3D labels
    maps: dict            # location -> map file record, for the locations that have one
    map_missing: list     # key frames whose location has no map expansion file

    def pickled(self, sc: _Scanned) -> bytes:
        self.spool.seek(sc.offset)
        return self.spool.read(sc.length)


def _survey(opt: PrepOptions, nusc, dataroot: Path) -> _Survey:
    """Pass 1: every scene scanned once and checked before a shard is written (files present, time unit, Occ3D
    labels, map files; PrepError or warning as configured). Each scene's records go to a spool file as soon as they
    are made (pickled: ~1 KB an image): the driver keeps ~100 bytes a scene instead of ~3.5 KB of Python objects an
    image."""
    occ_root = resolve_occ_root(opt.occ_root) if opt.occ_root else None
    maps = _MapFiles(dataroot, opt.follow_links)
    spool = tempfile.TemporaryFile(prefix="visionpad-prep-scan-")
    survey = _Survey([], spool, [], {}, [])
    missing, n_missing = [], 0
    try:
        for sc in scan(nusc, opt.split, opt.cameras, opt.lidar):
            nbytes = 0
            for fn, tok, kind in sc.files:
                try:
                    nbytes += (dataroot / fn).stat().st_size
                except FileNotFoundError:
                    n_missing += 1
                    if len(missing) < PREFLIGHT_SHOW:
                        missing.append((fn, tok, kind))
            if occ_root is not None:
                survey.occ_missing.extend(_attach_occupancy([sc], occ_root))
            survey.map_missing.extend(_map_missing(sc, maps, dataroot))
            blob = pickle.dumps({"token": sc.token, "name": sc.name, "cams": sc.cams, "keyframes": sc.keyframes},
                                protocol=pickle.HIGHEST_PROTOCOL)
            survey.scenes.append(_Scanned(spool.tell(), len(blob), nbytes, len(sc.cams), len(sc.keyframes), sc.name,
                                          sc.token))
            spool.write(blob)
        if n_missing:
            first = "\n".join(f"  {kind} {tok}: {fn}" for fn, tok, kind in missing)
            raise PrepError(f"preflight: {n_missing} file(s) referenced by the tables are missing under {dataroot} "
                            f"(first {len(missing)}):\n{first}\nno shard was written")
        survey.maps = maps.present()
        _report_occupancy(opt, survey, occ_root)
        _report_maps(opt, survey)
    except BaseException:
        spool.close()
        raise
    return survey


def _plan(scenes: list, target_bytes: float, max_images: int) -> list[list]:
    """Whole scenes, in order, grouped until a shard reaches ``target_bytes`` of source files or ``max_images``
    images (a scene larger than either is a shard of its own)."""
    groups, cur, cur_bytes, cur_images = [], [], 0, 0
    for sc in scenes:
        if cur and (cur_bytes + sc.nbytes > target_bytes or cur_images + sc.images > max_images):
            groups.append(cur)
            cur, cur_bytes, cur_images = [], 0, 0
        cur.append(sc)
        cur_bytes += sc.nbytes
        cur_images += sc.images
    if cur:
        groups.append(cur)
    return groups


def _spec_hash(scenes_json, opts: dict) -> str:
    return hashlib.sha256(json.dumps([scenes_json, opts], sort_keys=True).encode()).hexdigest()


def _done_record(out: Path, name: str, spec: str) -> dict | None:
    """The shard's done-record in ``out`` when it was written for the same content (``spec``)."""
    done = out / f"{name}.done.json"
    if not done.exists():
        return None
    try:
        rec = json.loads(done.read_text())
    except json.JSONDecodeError:
        return None
    return rec if rec.get("spec") == spec else None


def _reusable(out: Path, name: str, spec: str, store_at=None) -> dict | None:
    """The shard's done-record if its files verify against it (resume after a crash): in ``out``, or, with
    ``store_at`` = (filesystem, root) of an object-store ``--out``, on the store, where a Ray task uploaded them
    itself (size, then sha256 read back: the done-record is what the task hashed as it wrote)."""
    rec = _done_record(out, name, spec)
    if rec is None:
        return None
    files = rec["files"].values()
    if all((out / f["file"]).exists() and (out / f["file"]).stat().st_size == f["bytes"] and
           sha256_file(out / f["file"]) == f["sha256"] for f in files):
        return rec
    if store_at is None:
        return None
    fs, root = store_at
    try:
        for f in files:
            path = f"{root}/{f['file']}"
            if store.object_size(fs, path) != f["bytes"] or store.remote_sha256(fs, path, f["bytes"]) != f["sha256"]:
                return None
    except (OSError, ShardError):
        return None
    return rec


EXECUTORS = ("local", "ray")
# what the shard writer makes of the same records: 2 = PNG sources and distorted cameras stored as JPEG (1 rejected
# PNGs); part of a shard's spec, so that a done-record written by another writer is not reused on resume
SHARD_WRITER_VERSION = 2
# jobs handed to each worker at a time: one it writes, one ready, so that a worker never waits on the driver
# reading the next group from the spool, and the driver holds the records of a few shards, not of all
JOBS_PER_WORKER = 2


def _report_occupancy(opt: PrepOptions, survey: _Survey, occ_root: Path | None) -> None:
    """The key frames without Occ3D labels: fatal with --strict, else a warning."""
    missing = survey.occ_missing
    if occ_root is None or not missing:
        return
    n_kf = sum(sc.keyframes for sc in survey.scenes)
    if opt.strict:
        raise PrepError(f"--strict: {len(missing)} of {n_kf} key frame(s) have no labels.npz under {occ_root}, "
                        f"first: {missing[0]['expected']}")
    logger.warning("%d of %d key frame(s) have no Occ3D labels under %s (listed in %s)", len(missing), n_kf,
                   occ_root, OCC_MISSING_NAME)


def _report_maps(opt: PrepOptions, survey: _Survey) -> None:
    """The key frames whose location has no map expansion file: fatal with --strict, else a warning."""
    missing = survey.map_missing
    if not missing:
        return
    files = sorted({m["expected"] for m in missing})
    if opt.strict:
        raise PrepError(f"--strict: {len(missing)} key frame(s) have no map expansion (missing {', '.join(files)})")
    logger.warning("%d key frame(s) have no map expansion (missing %s; listed in %s): the map task cannot use them",
                   len(missing), ", ".join(files), MAP_MISSING_NAME)


def _output_folder(opt: PrepOptions, out_root: str, out_local: bool) -> Path:
    """The local folder the shards are written to (``--out`` itself, or the staging folder of an object store)."""
    out = Path(out_root) if out_local else Path(opt.staging or default_staging(str(opt.out)))
    if not out_local:
        logger.info("staging %s in %s before upload", redact(opt.out), out)
    if out.exists() and not out.is_dir():
        raise PrepError(f"--out {str(out)!r} is a file, not a folder for shards")
    if not out_local and not opt.staging:
        # the default staging folder lives in the shared cache: done-records planted there by someone else would
        # be believed and uploaded, so it is this user's own (0700) or refused
        try:
            private_dir(out.parent, "prep staging folder")
            private_dir(out, "prep staging folder")
        except UnsafeCache as e:
            raise PrepError(str(e)) from None
    out.mkdir(parents=True, exist_ok=True)
    stale = remove_stale_tmp(out)
    if stale:
        logger.info("removed %d temp file(s) left by an interrupted run", stale)
    return out


def _jobs(opt: PrepOptions, survey: _Survey, groups: list, out: Path, dataroot: Path, reused: list, store_at=None,
          first: int = 0):
    """Pass 2, one shard at a time: the job of each group of the plan, its scenes read back from the spool; a shard
    already written with the same content (verified) is kept instead, its record appended to ``reused``. Shards are
    numbered from ``first`` (the shards of the dataroots before this one)."""
    fmt_opts = {"schema_version": schema.SCHEMA_VERSION, "image_size": opt.image_size, "check_decode": opt.check_decode,
                "writer": SHARD_WRITER_VERSION}
    for i, group in enumerate(groups, first):
        name = f"shard-{i:05d}"
        pickled = [survey.pickled(sc) for sc in group]
        scenes_json = [pickle.loads(b) for b in pickled]  # the spool this run wrote itself
        group_maps = {loc: survey.maps[loc] for loc in sorted({kf["map_location"] for s in scenes_json
                                                               for kf in s["keyframes"]}) if loc in survey.maps}
        spec = _spec_hash(scenes_json, {**fmt_opts, "maps": {k: (v["sha256"], v["patch_half_m"], CONTOUR_RULE)
                                                            for k, v in group_maps.items()}})
        rec = _reusable(out, name, spec, store_at)
        if rec is not None:
            reused.append(rec)
            continue
        del scenes_json  # the job carries the pickled records: the driver holds ~1 KB an image while it waits
        yield {"name": name, "out": str(out), "dataroot": str(dataroot), "scenes": pickled, "spec": spec,
               "image_size": opt.image_size, "check_decode": opt.check_decode, "maps": group_maps,
               "follow_links": opt.follow_links, "occ_root": str(resolve_occ_root(opt.occ_root)) if opt.occ_root else ""}


def worker_pool(opt: PrepOptions) -> ProcessPoolExecutor | None:
    """The local pool of ``--workers`` processes, started before the devkit's tables are loaded. A worker forked
    after the load shares the tables' pages with the driver, but every object it allocates lands in pages of the
    driver's fragmented heap and copies them: 1.8 GB private per worker at trainval size, measured. A fork pool
    starts all its processes at its first task, so one no-op forks them now (no __main__ guard needed, as with
    fork)."""
    if opt.executor != "local" or opt.workers <= 1:
        return None
    pool = ProcessPoolExecutor(opt.workers)
    pool.submit(int).result()
    return pool


def _write_shards(opt: PrepOptions, jobs, n_jobs: int, write, finish, out_local: bool = True, pool=None) -> None:
    """Every job of the iterable ``jobs`` (at most ``n_jobs``) through ``write``: on Ray, in ``pool``, or here;
    ``finish(result)`` as each one ends. Jobs are drawn only as workers free up (JOBS_PER_WORKER each). On
    Ray with an object-store ``--out`` each task uploads its own shard (no folder shared between the nodes)."""
    if opt.executor == "ray" and n_jobs:
        from .ray_executor import run_on_ray, writing_to_store

        task = write if out_local else writing_to_store(write, opt.out)
        for res in run_on_ray(jobs, task, opt.ray_address, JOBS_PER_WORKER):
            finish(res)
    elif pool is not None and n_jobs > 1:
        pending: set = set()

        def drain(limit: int) -> None:  # finish jobs until fewer than ``limit`` are queued
            nonlocal pending
            while len(pending) >= max(limit, 1):
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    finish(f.result())

        try:
            for job in jobs:
                pending.add(pool.submit(write, job))
                drain(JOBS_PER_WORKER * opt.workers)
            drain(1)
        except BaseException:
            for f in pending:  # a failed shard ends the run: the queued ones are not started
                f.cancel()
            raise
    else:
        for job in jobs:
            finish(write(job))


# PrepOptions that are local paths or how this machine ran: not written into the shards
LOCAL_OPTIONS = ("dataroot", "out", "workers", "executor", "ray_address", "occ_root", "staging", "follow_links",
                 "dataroots", "collection")
# options added later, written only when set: the index of a prep without them stays as it was
OMITTED_WHEN_NONE = ("cameras",)
OMITTED_WHEN_DEFAULT = {"shard_max_images": PrepOptions.shard_max_images}


def _custom_splits(dataroot: Path, version: str) -> dict | None:
    """The dataroot's own ``<version>/splits.json`` (split -> scene names), recorded so that no reader needs the
    dataroot to resolve them; PrepError when it is not that."""
    p = dataroot / version / "splits.json"
    if not p.is_file():
        return None
    try:
        return read_splits_file(p)
    except SplitError as e:
        raise PrepError(str(e)) from None


def _index(opt: PrepOptions, sources, results, rejected, survey: _Survey, maps: list) -> ShardIndex:
    shards = tuple(ShardRecord(r["name"], tuple(r["scenes"]), tuple(r["scene_names"]),
                               {t: FileRecord(**f) for t, f in r["files"].items()}, r.get("source", 0))
                   for r in results)
    recorded = []
    for root, version in sources:
        dataroot_id = dataroots.fingerprint(root, version)
        dataroots.remember(dataroot_id, root)   # this machine finds it again; the index names no path
        recorded.append(Source("", version, opt.split, dataroot_id, _custom_splits(root, version)))
    map_missing = survey.map_missing
    return ShardIndex(
        source=recorded[0], sources=tuple(recorded) if len(recorded) > 1 else (),
        options={k: v for k, v in asdict(opt).items() if k not in LOCAL_OPTIONS and
                 not (k in OMITTED_WHEN_NONE and v is None) and
                 not (k in OMITTED_WHEN_DEFAULT and v == OMITTED_WHEN_DEFAULT[k])},
        num_scenes=len(survey.scenes), num_images=sum(s.files["cams"].rows for s in shards),
        num_keyframes=sum(s.files["keyframes"].rows for s in shards), num_rejected=len(rejected),
        occupancy=None if not opt.occ_root else OccupancyInfo(
            "occ3d-nuscenes", "",  # the labels' local folder is not written into the shards
            sum(res.get("occ_labelled", 0) for res in results), len(survey.occ_missing)),
        map=MapInfo("nuscenes-map-expansion", MAP_PATCH_HALF_M, tuple(loc for loc, _ in maps),
                    tuple(sha for _, sha in maps),
                    tuple(sorted({m["expected"] for m in map_missing})),
                    sum(res.get("map_keyframes", 0) for res in results), len(map_missing), CONTOUR_RULE),
        shards=shards)


def _publish(opt: PrepOptions, out: Path, out_fs, out_root: str, index: ShardIndex):
    """Upload the staged shards of an object-store ``--out`` (index last) and remove the staging folder."""
    try:
        published = publish(out, out_fs, out_root, index)
    except (ShardError, OSError) as e:
        raise PrepError(f"--out {redact(opt.out)}: upload failed ({e}); the staged shards in {out} are kept, and a "
                        "re-run resumes the upload") from None
    shutil.rmtree(out)
    return published


def _disjoint(sources, surveys) -> None:
    """A scene name or token that two dataroots share is refused: the shards name scenes by both."""
    seen = {}
    for (root, version), sv in zip(sources, surveys):
        for sc in sv.scenes:
            for what, key in (("scene name", sc.name), ("scene token", sc.token)):
                other = seen.setdefault((what, key), (root, version))
                if other != (root, version):
                    raise PrepError(f"{what} {key!r} is in both {other[0]} ({other[1]}) and {root} ({version}): the "
                                    "shards of one prep name each scene once (prepare them into separate folders)")


def _merged_maps(surveys) -> list[tuple[str, str]]:
    """(location, sha256) of every map file read, each once: two dataroots may hold different maps of one location
    (each shard's key frames are cut from its own dataroot's)."""
    return sorted({(loc, m["sha256"]) for sv in surveys for loc, m in sv.maps.items()})


def _convert(opt: PrepOptions, sources, out_fs, out_root: str, out_local: bool, write, progress, pool):
    """Load, survey and write every shard of every dataroot: (records written, records kept, the surveys, the local
    output folder, each shard's source position)."""
    if len(sources) > 1 and opt.occ_root:
        raise PrepError("--occ-root with several dataroots: one Occ3D folder cannot be told apart per dataroot; "
                        "prepare them into separate folders")
    surveys = []
    try:
        for root, version in sources:
            surveys.append(_survey(opt, load_nuscenes(str(root), version), root))
        _disjoint(sources, surveys)
        out = _output_folder(opt, out_root, out_local)
        reused: list = []
        results: list = []
        source_of: dict = {}

        def finish(res):
            atomic_write_json(out / f"{res['name']}.done.json", res)
            results.append(res)
            if progress:
                progress(res["files"]["cams"]["rows"] + len(res["rejected"]))

        # on Ray, tasks upload to an object-store --out themselves: a re-run finds their shards there
        store_at = (out_fs, out_root) if not out_local and opt.executor == "ray" else None
        plans = [_plan(sv.scenes, opt.shard_size_mb * 2**20, opt.shard_max_images) for sv in surveys]

        def all_jobs():
            first = 0
            for k, ((root, _), sv, groups) in enumerate(zip(sources, surveys, plans)):
                for i in range(first, first + len(groups)):
                    source_of[f"shard-{i:05d}"] = k
                yield from _jobs(opt, sv, groups, out, root, reused, store_at, first)
                first += len(groups)

        _write_shards(opt, all_jobs(), sum(len(g) for g in plans), write, finish, out_local, pool)
    finally:
        for sv in surveys:
            sv.spool.close()
    return results, reused, surveys, out, source_of


def run_prep(opt: PrepOptions, progress=None, write=write_shard) -> dict:
    """Convert; returns a summary dict. ``progress(n_images)`` is called as shards finish. ``write``: the function
    that writes one shard (``shard_writer.write_shard``; the tests inject worker faults through it).

    Two passes over the scenes keep the driver's memory at the devkit's own tables plus a few shards' records:
    the survey scans and checks every scene and spools its records; then each shard's scenes are read back from the
    spool as a worker frees up."""
    t0 = time.time()
    if opt.executor not in EXECUTORS:
        raise PrepError(f"--executor must be one of {', '.join(EXECUTORS)}, got {opt.executor!r}")
    if opt.shard_max_images < 1:
        raise PrepError(f"--shard-max-images must be at least 1, got {opt.shard_max_images}")
    try:
        out_fs, out_root, out_local = store.filesystem(opt.out)
    except ShardError as e:
        raise PrepError(f"--out: {e}") from None
    sources = prep_sources(opt)
    pool = worker_pool(opt)
    try:
        results, reused, surveys, out, source_of = _convert(opt, sources, out_fs, out_root, out_local, write,
                                                            progress, pool)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    survey = _Survey([sc for sv in surveys for sc in sv.scenes], None, [m for sv in surveys for m in sv.occ_missing],
                     {}, [m for sv in surveys for m in sv.map_missing])   # every dataroot's; maps: _merged_maps
    if reused:
        logger.info("resumed: %d shard(s) verified and kept, %d written", len(reused), len(results))
    results = [{**r, "source": source_of[r["name"]]} for r in sorted(results + reused, key=lambda r: r["name"])]
    rejected = [r for res in results for r in res["rejected"]]
    if rejected and opt.strict:
        raise PrepError(f"--strict: {len(rejected)} image(s) rejected, first: {rejected[0]}")
    atomic_write_bytes(out / REJECTED_NAME, "".join(json.dumps(r) + "\n" for r in rejected).encode())
    atomic_write_bytes(out / OCC_MISSING_NAME, "".join(json.dumps(r) + "\n" for r in survey.occ_missing).encode())
    atomic_write_bytes(out / MAP_MISSING_NAME, "".join(json.dumps(r) + "\n" for r in survey.map_missing).encode())
    index = _index(opt, sources, results, rejected, survey, _merged_maps(surveys))
    index = replace(index, cams_meta=write_cams_meta(out, [sh.files["cams"].file for sh in index.shards]))
    if index.cams_meta is None:
        (out / schema.CAMS_META_NAME).unlink(missing_ok=True)   # an earlier prep's, which this index does not describe
    write_index(out, index)
    stale = remove_unlisted_shards(out, {r["name"] for r in results})
    if stale:
        logger.info("removed %d shard file(s) of an earlier prep that the new index does not list", stale)
    published = None if out_local else _publish(opt, out, out_fs, out_root, index)
    shards = index.shards
    summary = {"scenes": len(survey.scenes), "shards": len(shards), "images": index.num_images,
               "keyframes": index.num_keyframes, "rejected": len(rejected), "bytes": sum(s.nbytes() for s in shards),
               "seconds": round(time.time() - t0, 3), "reused_shards": len(reused),
               "occ_labelled": index.occupancy.labelled_keyframes if index.occupancy else 0,
               "occ_missing": len(survey.occ_missing), "map_keyframes": index.map.labelled_keyframes,
               "map_missing": len(survey.map_missing), "published": published}
    logger.debug("prep done: %s", summary)
    return summary


def remove_unlisted_shards(out: Path, names: set[str]) -> int:
    """Delete ``shard-*`` files (tables and done-records) whose shard the index just written does not list, so
    a folder re-prepared with other options (fewer shards) holds only what its index describes."""
    n = 0
    for p in out.glob("shard-*"):
        if p.name.split(".", 1)[0] not in names:
            p.unlink()
            n += 1
    return n


def format_summary(summary: dict) -> str:
    """One readable line of a ``run_prep`` summary."""
    s = (f"{summary['scenes']} scenes -> {summary['shards']} shard(s) ({summary['reused_shards']} kept from an earlier run), "
         f"{summary['images']} images, {summary['keyframes']} key frames, {summary['rejected']} rejected, "
         f"{summary['bytes'] / 2**20:.1f} MB in {summary['seconds']:.1f} s")
    if summary.get("published"):
        p = summary["published"]
        s += (f"; uploaded {p['uploaded_shards']} shard(s) ({p['kept_shards']} already on the store, "
              f"{p['removed_objects']} stale object(s) removed)")
    if summary.get("occ_labelled") or summary.get("occ_missing"):
        s += f"; Occ3D labels on {summary['occ_labelled']} key frames ({summary['occ_missing']} without)"
    if summary.get("map_keyframes") or summary.get("map_missing"):
        s += f"; map vectors on {summary['map_keyframes']} key frames ({summary['map_missing']} without)"
    return s
