"""A run folder and what it holds: ``config.json`` (resolved), ``scenes.json`` (the scenes trained on),
``metrics.jsonl`` (one line per step), ``previews/*.png`` and ``checkpoints/{last,best}.pt``."""

from __future__ import annotations

import datetime
import fcntl
import json
import logging
import os
import shutil
import socket
from pathlib import Path

from visionpad.io_utils import UnsafeCache, atomic_write_bytes, open_lock, remove_stale_tmp

from .checkpoint import ResumeError

logger = logging.getLogger(__name__)
METRICS_NAME = "metrics.jsonl"
SCENES_NAME = "scenes.json"
CONFIG_NAME = "config.json"
TENSORBOARD_NAME = "tensorboard"  # train.tensorboard_log writes its events here
LOCK_NAME = ".lock"


class RunLocked(RuntimeError):
    """Another process holds the run folder."""


class LinkedFolder(ValueError):
    """A run folder's own subfolder (or file) is a symbolic link: writing through it would change files elsewhere."""


def own_subfolder(root, name: str) -> Path:
    """RUN/NAME created as a folder of the run (what evaluation, validation and TensorBoard write into), refused
    when it is a symbolic link: a stranger's run folder may have planted one towards any folder of this machine.
    Checked after the ``mkdir`` too (``lstat``: a link is never followed here)."""
    path = Path(root) / name
    if path.is_symlink():
        raise LinkedFolder(f"{path}: a symbolic link: a run folder holds its own files; remove the link or evaluate "
                           "into another --out")
    path.mkdir(parents=True, exist_ok=True)
    if path.is_symlink() or not path.is_dir():
        raise LinkedFolder(f"{path}: not a folder of the run (replaced while it was created): refused")
    return path


class FolderLock:
    """An exclusive ``flock`` on RUN/.lock, held while the run lives. The kernel drops it when the holding process
    ends in any way (kill -9 included), so a lock left by a dead run is simply taken, with a notice naming it; the
    file says who holds it (host, pid, start time) for the message a second job gets. flock works across processes
    of one machine and, on NFSv4 and most cluster file systems, across machines."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.fd = open_lock(path)  # never through a link: a planted RUN/.lock -> elsewhere is refused
        except UnsafeCache as e:
            raise RunLocked(str(e)) from None
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._holder()
            os.close(self.fd)
            raise RunLocked(f"{path.parent} is in use by {holder} ({path}): one run per folder; wait for it, stop it, "
                            "or choose another --out") from None
        left = self._holder()
        if left != "an unknown process":
            logger.warning("%s: taking over the lock left by %s, which no longer holds it", path.parent, left)
        info = {"host": socket.gethostname(), "pid": os.getpid(),
                "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, (json.dumps(info) + "\n").encode(), 0)
        os.fsync(self.fd)

    def _holder(self) -> str:
        try:
            info = json.loads(os.pread(self.fd, 4096, 0).decode() or "{}")
            return f"pid {info['pid']} on {info['host']} since {info['started']}"
        except (ValueError, KeyError, OSError):
            return "an unknown process"

    def release(self) -> None:
        if self.fd is not None:
            os.ftruncate(self.fd, 0)  # nobody holds it: the next run takes it without a notice
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None


class RunFolder:
    def __init__(self, out):
        self.root = Path(out)
        self.checkpoints = self.root / "checkpoints"
        self.previews = self.root / "previews"
        self.metrics = self.root / METRICS_NAME
        self.scenes = self.root / SCENES_NAME
        self.config = self.root / CONFIG_NAME

    def lock(self) -> FolderLock:
        """Hold RUN/.lock (RunLocked naming the holder when another process has it)."""
        self.root.mkdir(parents=True, exist_ok=True)
        return FolderLock(self.root / LOCK_NAME)

    def prepare(self, resume: bool, overwrite: bool) -> None:
        """A new run starts in an empty run folder: one that holds an earlier run's records (metrics.jsonl or a
        checkpoint) is refused unless ``resume`` (continue it) or ``overwrite`` (remove those records first).
        Temp files of a checkpoint write that was killed are removed either way."""
        links = [p for p in (self.checkpoints, self.previews, self.root / TENSORBOARD_NAME, self.metrics, self.config,
                             self.scenes) if p.is_symlink()]
        if links:  # writing or deleting through them would change files outside the run folder
            raise ResumeError(f"{self.root}: {', '.join(p.name for p in links)} is a symbolic link: a run folder holds "
                              "its own files; remove the link or choose another --out")
        records = [p for p in (self.metrics, self.checkpoints / "last.pt", self.checkpoints / "best.pt") if p.exists()]
        if records and not resume:
            if not overwrite:
                raise ResumeError(f"{self.root} holds an earlier run ({', '.join(p.name for p in records)}): pass "
                                  "--resume to continue it, --overwrite to start again, or choose another --out")
            for p in records:
                p.unlink()
            for p in self.previews.glob("*.png"):
                p.unlink()
        if not resume and (self.root / TENSORBOARD_NAME).is_dir():  # events of an overwritten (or unrecorded) run
            shutil.rmtree(self.root / TENSORBOARD_NAME)
        self.previews.mkdir(parents=True, exist_ok=True)
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        if remove_stale_tmp(self.checkpoints):
            logger.info("removed temp files of an interrupted checkpoint write in %s", self.checkpoints)

    def truncate_metrics(self, step: int) -> None:
        """Keep the metrics lines up to ``step`` (those written after the checkpoint a run resumes from go)."""
        if self.metrics.exists():
            keep = [ln for ln in self.metrics.read_text().splitlines() if ln and json.loads(ln)["step"] <= step]
            atomic_write_bytes(self.metrics, "".join(ln + "\n" for ln in keep).encode())


def trained_scenes_scored(checkpoint, scene_names) -> list[str]:
    """The scenes among ``scene_names`` that the run of ``checkpoint`` (RUN/checkpoints/x.pt, with
    RUN/scenes.json) trained on; logged as a warning: their scores measure memory, not generalisation."""
    path = Path(checkpoint).resolve().parent.parent / SCENES_NAME
    if not path.exists():
        return []
    try:
        trained = set(json.loads(path.read_text())["scene_names"])
    except (ValueError, KeyError):
        return []
    leak = sorted(trained & set(scene_names))
    if leak:
        logger.warning("%d evaluated scene(s) were training scenes of %s (%s): these scores are not held-out",
                       len(leak), path.parent, ", ".join(leak[:5]) + (" ..." if len(leak) > 5 else ""))
    return leak
