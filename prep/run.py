"""Orchestration of ``visionpad prep``: scan -> preflight -> plan -> write shards -> index last."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

from visionpad.io_utils import atomic_write_bytes, atomic_write_json, remove_stale_tmp, sha256_file
from visionpad.safe_paths import redact
from visionpad.shards import dataroots, schema, store
from visionpad.shards.errors import ShardError, SplitError
from visionpad.shards.splits import read_splits_file
from visionpad.shards.index import (MAP_MISSING_NAME, OCC_MISSING_NAME, REJECTED_NAME, FileRecord, MapInfo,
                                    OccupancyInfo, ShardIndex, ShardRecord, Source, write_index)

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
    shard_size_mb: float = 512.0                # whole scenes are grouped until a shard reaches this
    strict: bool = False                        # a rejected image, or a location without its map expansion file,
                                                # fails the run instead of being listed
    check_decode: bool = False                  # fully decode every JPEG (slower; finds entropy corruption)
    occ_root: str | None = None                 # Occ3D gts folder (<scene>/<sample_token>/labels.npz) to carry in
    staging: str | None = None                  # local folder a remote --out is written in first (default: cache)
    executor: str = "local"                     # local (this machine's process pool, --workers) | ray (Ray tasks)
    ray_address: str | None = None              # executor=ray: the cluster to join (None: RAY_ADDRESS, else a local one)
    cameras: tuple | None = None                # camera channels taken (None: every camera sensor of the tables)


def parse_image_size(s: str) -> tuple[int, int] | None:
    if s == "original":
        return None
    try:
        w, h = (int(x) for x in s.lower().split("x"))
        assert w > 0 and h > 0
    except (ValueError, AssertionError):
        raise PrepError(f"--image-size must be 'original' or WxH like 800x450, got {s!r}") from None
    return w, h


def _preflight(dataroot: Path, scenes) -> dict[str, int]:
    """Size of every file the shards need; PrepError with the exact count if any is missing."""
    sizes, missing = {}, []
    for sc in scenes:
        for fn, tok, kind in sc.files:
            p = dataroot / fn
            try:
                sizes[fn] = p.stat().st_size
            except FileNotFoundError:
                missing.append((fn, tok, kind))
    if missing:
        first = "\n".join(f"  {kind} {tok}: {fn}" for fn, tok, kind in missing[:PREFLIGHT_SHOW])
        raise PrepError(f"preflight: {len(missing)} file(s) referenced by the tables are missing under "
                        f"{dataroot} (first {min(PREFLIGHT_SHOW, len(missing))}):\n{first}\nno shard was written")
    return sizes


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


def _attach_maps(scenes, dataroot: Path) -> tuple[dict, list[dict]]:
    """({location: {"file", "sha256", "patch_half_m"}} of the map files present, the key frames whose location has
    none)."""
    files = {loc: map_file(dataroot, loc) for loc in sorted({kf["map_location"] for sc in scenes
                                                            for kf in sc.keyframes})}
    maps = {loc: {"file": str(p), "sha256": sha256_file(p), "patch_half_m": MAP_PATCH_HALF_M}
            for loc, p in files.items() if p.is_file()}
    missing = [{"sample_token": kf["sample_token"], "scene": sc.name,  # relative to the dataroot, as the map is
                "expected": str(files[kf["map_location"]].relative_to(dataroot))}
               for sc in scenes for kf in sc.keyframes if kf["map_location"] not in maps]
    return maps, missing


def _plan(scenes, sizes, target_bytes) -> list[list]:
    groups, cur, cur_bytes = [], [], 0
    for sc in scenes:
        b = sum(sizes[fn] for fn, _, _ in sc.files)
        if cur and cur_bytes + b > target_bytes:
            groups.append(cur)
            cur, cur_bytes = [], 0
        cur.append(sc)
        cur_bytes += b
    if cur:
        groups.append(cur)
    return groups


def _spec_hash(scenes_json, opts: dict) -> str:
    return hashlib.sha256(json.dumps([scenes_json, opts], sort_keys=True).encode()).hexdigest()


def _reusable(out: Path, name: str, spec: str) -> dict | None:
    """The shard's done-record if its files exist and verify against it (resume after a crash)."""
    done = out / f"{name}.done.json"
    if not done.exists():
        return None
    try:
        rec = json.loads(done.read_text())
    except json.JSONDecodeError:
        return None
    if rec.get("spec") != spec:
        return None
    for f in rec["files"].values():
        p = out / f["file"]
        if not p.exists() or p.stat().st_size != f["bytes"] or sha256_file(p) != f["sha256"]:
            return None
    return rec


EXECUTORS = ("local", "ray")
# what the shard writer makes of the same records: 2 = PNG sources and distorted cameras stored as JPEG (1 rejected
# PNGs); part of a shard's spec, so that a done-record written by another writer is not reused on resume
SHARD_WRITER_VERSION = 2


def _occupancy_labels(opt: PrepOptions, scenes) -> list[dict]:
    """Attach the Occ3D labels of ``--occ-root`` to the key frames; the key frames without one (fatal with --strict)."""
    if not opt.occ_root:
        return []
    occ_root = resolve_occ_root(opt.occ_root)
    occ_missing = _attach_occupancy(scenes, occ_root)
    n_kf = sum(len(sc.keyframes) for sc in scenes)
    if occ_missing and opt.strict:
        raise PrepError(f"--strict: {len(occ_missing)} of {n_kf} key frame(s) have no labels.npz under {occ_root}, "
                        f"first: {occ_missing[0]['expected']}")
    if occ_missing:
        logger.warning("%d of %d key frame(s) have no Occ3D labels under %s (listed in %s)", len(occ_missing),
                       n_kf, occ_root, OCC_MISSING_NAME)
    return occ_missing


def _map_expansion(opt: PrepOptions, scenes, dataroot: Path) -> tuple[dict, list[dict]]:
    """Attach the map expansion to the key frames: (maps by location, key frames without one; fatal with --strict)."""
    maps, map_missing = _attach_maps(scenes, dataroot)
    if map_missing:
        files = sorted({m["expected"] for m in map_missing})
        if opt.strict:
            raise PrepError(f"--strict: {len(map_missing)} key frame(s) have no map expansion (missing "
                            f"{', '.join(files)})")
        logger.warning("%d key frame(s) have no map expansion (missing %s; listed in %s): the map task cannot use "
                       "them", len(map_missing), ", ".join(files), MAP_MISSING_NAME)
    return maps, map_missing


def _output_folder(opt: PrepOptions, out_root: str, out_local: bool) -> Path:
    """The local folder the shards are written to (``--out`` itself, or the staging folder of an object store)."""
    out = Path(out_root) if out_local else Path(opt.staging or default_staging(str(opt.out)))
    if not out_local:
        logger.info("staging %s in %s before upload", redact(opt.out), out)
    if out.exists() and not out.is_dir():
        raise PrepError(f"--out {str(out)!r} is a file, not a folder for shards")
    out.mkdir(parents=True, exist_ok=True)
    stale = remove_stale_tmp(out)
    if stale:
        logger.info("removed %d temp file(s) left by an interrupted run", stale)
    return out


def _jobs(opt: PrepOptions, scenes, sizes, maps: dict, out: Path, dataroot: Path) -> tuple[list[dict], list[dict]]:
    """(shards to write, records of the shards already written with the same content, verified and kept)."""
    fmt_opts = {"schema_version": schema.SCHEMA_VERSION, "image_size": opt.image_size, "check_decode": opt.check_decode,
                "writer": SHARD_WRITER_VERSION}
    jobs, reused = [], []
    for i, group in enumerate(_plan(scenes, sizes, opt.shard_size_mb * 2**20)):
        name = f"shard-{i:05d}"
        scenes_json = [{"token": s.token, "name": s.name, "cams": s.cams, "keyframes": s.keyframes} for s in group]
        group_maps = {loc: maps[loc] for loc in sorted({kf["map_location"] for s in group for kf in s.keyframes})
                      if loc in maps}
        spec = _spec_hash(scenes_json, {**fmt_opts, "maps": {k: (v["sha256"], v["patch_half_m"])
                                                            for k, v in group_maps.items()}})
        rec = _reusable(out, name, spec)
        if rec is not None:
            reused.append(rec)
            continue
        jobs.append({"name": name, "out": str(out), "dataroot": str(dataroot), "scenes": scenes_json, "spec": spec,
                     "image_size": opt.image_size, "check_decode": opt.check_decode, "maps": group_maps})
    if reused:
        logger.info("resuming: %d shard(s) verified and kept, %d to write", len(reused), len(jobs))
    return jobs, reused


def _write_shards(opt: PrepOptions, jobs: list[dict], write, finish, out_local: bool = True) -> None:
    """Every job through ``write``: on Ray, in a process pool, or here; ``finish(result)`` as each one ends. On Ray
    with an object-store ``--out`` each task uploads its own shard (no folder shared between the nodes)."""
    if opt.executor == "ray" and jobs:
        from .ray_executor import run_on_ray, writing_to_store

        task = write if out_local else writing_to_store(write, opt.out)
        for res in run_on_ray(jobs, task, opt.ray_address):
            finish(res)
    elif opt.workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(min(opt.workers, len(jobs))) as ex:
            for res in ex.map(write, jobs):
                finish(res)
    else:
        for job in jobs:
            finish(write(job))


# PrepOptions that are local paths or how this machine ran: not written into the shards
LOCAL_OPTIONS = ("dataroot", "out", "workers", "executor", "ray_address", "occ_root", "staging")
# options added later, written only when set: the index of a prep without them stays as it was
OMITTED_WHEN_NONE = ("cameras",)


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


def _index(opt: PrepOptions, dataroot: Path, scenes, results, rejected, occ_missing, maps, map_missing) -> ShardIndex:
    shards = tuple(ShardRecord(r["name"], tuple(r["scenes"]), tuple(r["scene_names"]),
                               {t: FileRecord(**f) for t, f in r["files"].items()}) for r in results)
    dataroot_id = dataroots.fingerprint(dataroot, opt.version)
    dataroots.remember(dataroot_id, dataroot)   # this machine finds it again; the index names no path
    return ShardIndex(
        source=Source("", opt.version, opt.split, dataroot_id, _custom_splits(dataroot, opt.version)),
        options={k: v for k, v in asdict(opt).items() if k not in LOCAL_OPTIONS and
                 not (k in OMITTED_WHEN_NONE and v is None)},
        num_scenes=len(scenes), num_images=sum(s.files["cams"].rows for s in shards),
        num_keyframes=sum(s.files["keyframes"].rows for s in shards), num_rejected=len(rejected),
        occupancy=None if not opt.occ_root else OccupancyInfo(
            "occ3d-nuscenes", "",  # the labels' local folder is not written into the shards
            sum(res.get("occ_labelled", 0) for res in results), len(occ_missing)),
        map=MapInfo("nuscenes-map-expansion", MAP_PATCH_HALF_M, tuple(sorted(maps)),
                    tuple(maps[k]["sha256"] for k in sorted(maps)),
                    tuple(sorted({m["expected"] for m in map_missing})),
                    sum(res.get("map_keyframes", 0) for res in results), len(map_missing)),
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


def run_prep(opt: PrepOptions, progress=None, write=write_shard) -> dict:
    """Convert; returns a summary dict. ``progress(n_images)`` is called as shards finish. ``write``: the function
    that writes one shard (``shard_writer.write_shard``; the tests inject worker faults through it)."""
    t0 = time.time()
    if opt.executor not in EXECUTORS:
        raise PrepError(f"--executor must be one of {', '.join(EXECUTORS)}, got {opt.executor!r}")
    try:
        out_fs, out_root, out_local = store.filesystem(opt.out)
    except ShardError as e:
        raise PrepError(f"--out: {e}") from None
    dataroot = Path(opt.dataroot).resolve()
    nusc = load_nuscenes(str(dataroot), opt.version)
    scenes = scan(nusc, opt.split, opt.cameras)
    sizes = _preflight(dataroot, scenes)
    occ_missing = _occupancy_labels(opt, scenes)
    maps, map_missing = _map_expansion(opt, scenes, dataroot)
    out = _output_folder(opt, out_root, out_local)
    jobs, reused = _jobs(opt, scenes, sizes, maps, out, dataroot)
    results = list(reused)

    def finish(res):
        atomic_write_json(out / f"{res['name']}.done.json", res)
        results.append(res)
        if progress:
            progress(res["files"]["cams"]["rows"] + len(res["rejected"]))

    _write_shards(opt, jobs, write, finish, out_local)
    results.sort(key=lambda r: r["name"])
    rejected = [r for res in results for r in res["rejected"]]
    if rejected and opt.strict:
        raise PrepError(f"--strict: {len(rejected)} image(s) rejected, first: {rejected[0]}")
    atomic_write_bytes(out / REJECTED_NAME, "".join(json.dumps(r) + "\n" for r in rejected).encode())
    atomic_write_bytes(out / OCC_MISSING_NAME, "".join(json.dumps(r) + "\n" for r in occ_missing).encode())
    atomic_write_bytes(out / MAP_MISSING_NAME, "".join(json.dumps(r) + "\n" for r in map_missing).encode())
    index = _index(opt, dataroot, scenes, results, rejected, occ_missing, maps, map_missing)
    write_index(out, index)
    stale = remove_unlisted_shards(out, {r["name"] for r in results})
    if stale:
        logger.info("removed %d shard file(s) of an earlier prep that the new index does not list", stale)
    published = None if out_local else _publish(opt, out, out_fs, out_root, index)
    shards = index.shards
    summary = {"scenes": len(scenes), "shards": len(shards), "images": index.num_images,
               "keyframes": index.num_keyframes, "rejected": len(rejected), "bytes": sum(s.nbytes() for s in shards),
               "seconds": round(time.time() - t0, 3), "reused_shards": len(reused),
               "occ_labelled": index.occupancy.labelled_keyframes if index.occupancy else 0,
               "occ_missing": len(occ_missing), "map_keyframes": index.map.labelled_keyframes,
               "map_missing": len(map_missing), "published": published}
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
