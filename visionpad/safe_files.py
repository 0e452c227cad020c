"""Opening the files of someone else's dataroot: one rule for every source file that prep copies or parses (camera
images, LiDAR sweeps, Occ3D labels, map expansion files, splits.json).

A file named by the tables is opened only when (1) it resolves inside its root (a symbolic link that stays inside
is followed; one that leads out of it, anywhere on the path, is refused, unless the user vouches for the dataroot
with ``follow_links``: a dataroot whose folders live on other disks), (2) it is a regular file (a FIFO would hang
prep, a device never ends) and (3) it holds at most the bytes its kind allows, checked on the open descriptor before
anything is read or allocated. The final component is opened with ``O_NOFOLLOW`` and checked with ``fstat`` on
that descriptor, so a link swapped in after the check is not followed.

Why not a library: ``openat2(RESOLVE_BENEATH)`` does this in one call but is Linux-only and not in Python's
standard library; ``os.path.realpath`` plus ``O_NOFOLLOW`` and ``fstat`` is the portable form.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

# the most bytes a source file of each kind may hold (checked before it is read)
MAX_BYTES = {
    "camera image": 256 << 20,   # an 8192 x 8192 JPEG (the header check's cap) at quality 100 is ~60 MB; PNG sources more
    "lidar sweep": 512 << 20,    # 5 float32 a point: 26 M points (a nuScenes LIDAR_TOP sweep is ~35 k points, 0.7 MB)
    "occupancy labels": 64 << 20,  # Occ3D's 200 x 200 x 16 labels.npz is ~0.1 MB compressed, 1.9 MB stored
    # the devkit's NuScenesMap parses the whole JSON (about 10 bytes of Python objects per byte of text); the map
    # expansion v1.3 files of nuScenes are each far below this bound
    "map expansion": 1 << 30,
    "splits": 64 << 20,          # <version>/splits.json: scene names per split (nuScenes trainval's is ~30 KB)
}
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_NONBLOCK = getattr(os, "O_NONBLOCK", 0)


class UnsafeFile(ValueError):
    """A source file that leaves its root, is no regular file, or is larger than its kind allows."""


class SourceFiles:
    """The files of one root (a dataroot, an Occ3D folder), opened by the rule above; folders resolved once."""

    def __init__(self, root, follow_links: bool = False):
        self.root, self.follow_links = Path(os.path.realpath(root)), follow_links
        self._dirs: dict[str, Path] = {}

    def _inside(self, path: Path) -> bool:
        return self.follow_links or path == self.root or path.is_relative_to(self.root)

    def resolve(self, path) -> Path:
        """The path with its folders resolved (kept: a dataroot has few folders), refused when they lead out of the
        root; the final component is left for :meth:`open` to refuse or follow."""
        folder, name = os.path.split(os.fspath(path))
        real = self._dirs.get(folder)
        if real is None:
            real = Path(os.path.realpath(folder))
            if not self._inside(real):
                raise UnsafeFile(f"{path}: its folder is a link to {real}, outside the root {self.root}: refused "
                                 "(prep --follow-links reads a dataroot whose folders live elsewhere)")
            self._dirs[folder] = real
        return real / name

    def open(self, path, kind: str):
        """(unbuffered binary file, size) of ``path``, by the rule above; UnsafeFile naming the file otherwise."""
        target = self.resolve(path)
        try:
            fd = os.open(target, os.O_RDONLY | _NOFOLLOW | _NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        except OSError as e:
            if e.errno != errno.ELOOP:  # ELOOP: the file is a link, resolved and checked below
                raise
            real = Path(os.path.realpath(target))
            if not self._inside(real):
                raise UnsafeFile(f"{path}: a link to {real}, outside the root {self.root}: refused (prep "
                                 "--follow-links reads a dataroot whose files live elsewhere)") from None
            fd = os.open(real, os.O_RDONLY | _NOFOLLOW | _NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise UnsafeFile(f"{path}: not a regular file (a FIFO, device or folder): refused")
            if st.st_size > MAX_BYTES[kind]:
                raise UnsafeFile(f"{path}: {st.st_size} bytes, more than a {kind} may hold ({MAX_BYTES[kind]}): "
                                 "refused before reading it")
            if _NONBLOCK:
                os.set_blocking(fd, True)
            return os.fdopen(fd, "rb", buffering=0), st.st_size
        except BaseException:
            os.close(fd)
            raise

    def read_bytes(self, path, kind: str) -> bytes:
        f, size = self.open(path, kind)
        with f:
            data = f.read(size + 1)
        if len(data) > size:  # it grew after the check: a file that changes under the reader is refused
            raise UnsafeFile(f"{path}: grew while it was read: refused")
        return data
