"""Where a view goes (a ``.rrd`` file written whole or not at all, a spawned viewer, or a served one) and the order
things are logged in: the scene's images and key frames over the ``time`` and ``keyframe`` timelines, then, with a
checkpoint, the model's outputs at each key frame."""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from visionpad.io_utils import create_tmp, fsync_dir

from ...datasets.source import ShardSource
from . import scene as sc

logger = logging.getLogger(__name__)
APPLICATION_ID = "visionpad"
SERVE_MEMORY = "8GiB"   # what --serve buffers for late viewers (Rerun drops the oldest data beyond it; a nuScenes
                        # scene's images at 12 Hz are about 0.2 GB)


@dataclass
class ViewOptions:
    shards: str
    scene: str | None = None          # a scene name; None: the folder's first scene
    samples: tuple = ()               # key frames (sample tokens) to show; () = every key frame of the scene
    keyframes_only: bool = False      # only key-frame images (not the sweeps between them)
    checkpoint: str | None = None     # a pre-training checkpoint: renders, Gaussians, velocity per key frame
    out: str | None = None            # FILE.rrd
    spawn: bool = False               # a native viewer on this machine
    serve: bool = False               # a web viewer served from this machine


def _open(opts: ViewOptions, recording_id: str):
    """(recording stream, temp file or None). Exactly one destination."""
    rr = sc._rr()
    chosen = [n for n, on in (("--out", opts.out), ("--spawn", opts.spawn), ("--serve", opts.serve)) if on]
    if len(chosen) != 1:
        raise sc.ViewError(f"give exactly one of --out FILE.rrd, --spawn, --serve (got {', '.join(chosen) or 'none'})")
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    rec.set_log_time_enabled(False)   # no wall-clock timeline: the same view twice is the same recording
    if opts.spawn:
        rec.spawn()
        return rec, None
    if opts.serve:   # the web viewer and the relay it reads from stay up until the process ends
        rr.serve_web_viewer(connect_to=rec.serve_relay(server_memory_limit=SERVE_MEMORY), open_browser=False)
        return rec, None
    out = Path(opts.out)
    if out.suffix != ".rrd":
        raise sc.ViewError(f"--out {out}: expected a file name ending in .rrd")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = create_tmp(out)      # written beside OUT and renamed over it: never through a link at OUT
    os.close(fd)
    rec.save(str(tmp))
    return rec, tmp


def _close(rec, tmp: Path | None, out: str | None) -> None:
    rec.flush()
    if tmp is None:    # a spawned or served viewer keeps the stream
        return
    rec.disconnect()
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, out)
    fsync_dir(Path(out).parent)


def write_view(opts: ViewOptions, progress=None) -> dict:
    """Log the view; returns counts of what was logged (images, keyframes, model_keyframes)."""
    src = ShardSource(opts.shards)
    name = opts.scene or sc.scene_names(src)[0]
    if opts.scene is None:
        logger.info("no --scene: showing %s, the folder's first scene", name)
    scene = sc.load_scene(src, name)
    wanted = set(opts.samples)
    missing = wanted - {k["sample_token"] for k in scene.keyframes}
    if missing:
        raise sc.ViewError(f"{opts.shards}: scene {name}: no key frame {sorted(missing)[0]!r}")
    rid = hashlib.sha256(f"{src.fingerprint}/{name}/{sorted(wanted)}".encode()).hexdigest()[:32]
    rec, tmp = _open(opts, rid)
    try:
        counts = _log_all(rec, src, scene, wanted, opts, progress)
        _close(rec, tmp, opts.out)
    except BaseException:
        if tmp is not None:
            rec.disconnect()
            tmp.unlink(missing_ok=True)
        raise
    return counts


def _log_all(rec, src, scene, wanted: set, opts: ViewOptions, progress) -> dict:
    index = scene.keyframe_index()
    shown = [k for k in scene.keyframes if not wanted or k["sample_token"] in wanted]
    sc.log_static(rec, scene)
    images = 0
    for c in scene.cams:
        kf = index.get(c["sample_token"]) if c["is_key_frame"] else None
        if (opts.keyframes_only or wanted) and (kf is None or (wanted and c["sample_token"] not in wanted)):
            continue
        sc.set_time(rec, c["timestamp_us"], kf[0] if kf else None)
        sc.log_camera(rec, src, scene, c, f"world/cameras/{sc.entity_part(c['channel'])}")
        images += 1
    for kf in shown:
        i, t = index[kf["sample_token"]]
        sc.set_time(rec, t, i)
        sc.log_keyframe(rec, scene, kf)
        if progress:
            progress()
    counts = {"scene": scene.name, "images": images, "keyframes": len(shown), "model_keyframes": 0}
    if opts.checkpoint:
        from .model import log_model

        counts["model_keyframes"] = log_model(rec, opts.checkpoint, opts.shards, scene, {k["sample_token"] for k in shown})
    return counts
