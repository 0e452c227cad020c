"""Read and write Occ3D ``labels.npz`` files (``gts/<scene_name>/<sample_token>/labels.npz``).

The same reader serves label files and the bytes that ``visionpad prep --occ-root`` stores in the shards'
key-frame table, so training and evaluation read exactly what a user's Occ3D folder holds.
"""

from __future__ import annotations

import io
import tokenize
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from visionpad.io_utils import atomic_write_bytes
from visionpad.occupancy.classes import LABEL_ARRAYS, NUM_CLASSES, OCC3D_DIMS


class OccLabelError(ValueError):
    """A labels.npz that is not in the Occ3D format (the message names the file and the field)."""


@dataclass
class OccLabels:
    semantics: np.ndarray    # uint8 [X, Y, Z], 0..17 (17 = free)
    mask_lidar: np.ndarray   # bool [X, Y, Z]
    mask_camera: np.ndarray  # bool [X, Y, Z]: the voxels the Occ3D metric counts


def labels_path(gts_root: Path | str, scene_name: str, sample_token: str) -> Path:
    return Path(gts_root) / scene_name / sample_token / "labels.npz"


NPY_HEADER_MAX_BYTES = 4096   # an .npy header is 64-4096 bytes (numpy.lib.format)


# what numpy's .npy header parser (ast / tokenize) and the zip reader raise on bytes that are not a labels file
UNREADABLE = (ValueError, OSError, zipfile.BadZipFile, EOFError, SyntaxError, tokenize.TokenError, zlib.error,
              NotImplementedError)


def _member(zf: zipfile.ZipFile, k: str, where: str) -> np.ndarray:
    """Array ``k`` of a labels.npz, its declared size, shape and dtype checked before its data is read: a member
    whose header claims more than OCC3D_DIMS uint8 is refused without allocating it."""
    want = int(np.prod(OCC3D_DIMS))
    name = f"{k}.npy"
    if name not in zf.namelist():
        have = sorted(n.removesuffix(".npy") for n in zf.namelist())
        raise OccLabelError(f"{where}: no array {k!r} (has {have}; Occ3D labels.npz holds {', '.join(LABEL_ARRAYS)})")
    try:
        with zf.open(name) as f:
            version = np.lib.format.read_magic(f)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                           (2, 0): np.lib.format.read_array_header_2_0}.get(version)
            if read_header is None:
                raise OccLabelError(f"{where}: field {k!r} is .npy format {version}, expected 1.0 or 2.0")
            shape, fortran, dtype = read_header(f)
            if shape != OCC3D_DIMS:
                raise OccLabelError(f"{where}: field {k!r} has shape {shape}, expected {OCC3D_DIMS}")
            if dtype != np.uint8:
                raise OccLabelError(f"{where}: field {k!r} has dtype {dtype}, expected uint8")
            size = zf.getinfo(name).file_size
            if size > want + NPY_HEADER_MAX_BYTES:
                raise OccLabelError(f"{where}: field {k!r} declares {size} bytes, at most "
                                    f"{want + NPY_HEADER_MAX_BYTES} for {OCC3D_DIMS} uint8")
            raw = f.read(want + 1)
    except OccLabelError:
        raise
    except UNREADABLE as e:
        raise OccLabelError(f"{where}: field {k!r} unreadable ({(str(e).splitlines() or [type(e).__name__])[0][:160]})") from None
    if len(raw) != want:
        raise OccLabelError(f"{where}: field {k!r} holds {len(raw)} bytes of data, expected {want}")
    return np.frombuffer(raw, np.uint8).reshape(OCC3D_DIMS, order="F" if fortran else "C")


def decode_labels(data: bytes, where: str) -> OccLabels:
    """Parse and check labels.npz bytes: the three arrays, uint8 (masks 0/1), shape OCC3D_DIMS, labels 0..17; each
    member's size, shape and dtype checked before it is read (:func:`_member`)."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
        raise OccLabelError(f"{where}: not a readable .npz ({e})") from None
    with zf:
        arrays = {k: _member(zf, k, where) for k in LABEL_ARRAYS}
    top = int(arrays["semantics"].max())
    if top >= NUM_CLASSES:
        raise OccLabelError(f"{where}: field 'semantics' holds label {top}, expected 0..{NUM_CLASSES - 1}")
    for k in ("mask_lidar", "mask_camera"):
        if int(arrays[k].max()) > 1:
            raise OccLabelError(f"{where}: field {k!r} holds {int(arrays[k].max())}, expected 0 or 1")
    return OccLabels(arrays["semantics"], arrays["mask_lidar"].astype(bool), arrays["mask_camera"].astype(bool))


def read_labels(path: Path | str) -> OccLabels:
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise OccLabelError(f"{path}: cannot read ({e.strerror})") from None
    return decode_labels(data, str(path))


def encode_labels(labels: OccLabels) -> bytes:
    """labels.npz bytes as the Occ3D release writes them (np.savez_compressed, uint8 arrays)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, semantics=labels.semantics.astype(np.uint8),
                        mask_lidar=labels.mask_lidar.astype(np.uint8), mask_camera=labels.mask_camera.astype(np.uint8))
    return buf.getvalue()


def write_labels(path: Path | str, labels: OccLabels) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, encode_labels(labels))


def class_counts(labels: OccLabels) -> np.ndarray:
    """Voxels of each label [18] (int64) among the camera-visible ones (the voxels that train and score)."""
    return np.bincount(labels.semantics[labels.mask_camera].ravel(), minlength=NUM_CLASSES).astype(np.int64)
