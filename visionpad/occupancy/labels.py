"""Read and write Occ3D ``labels.npz`` files (``gts/<scene_name>/<sample_token>/labels.npz``).

The same reader serves label files and the bytes that ``visionpad prep --occ-root`` stores in the shards'
key-frame table, so training and evaluation read exactly what a user's Occ3D folder holds.
"""

from __future__ import annotations

import io
import zipfile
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


def decode_labels(data: bytes, where: str) -> OccLabels:
    """Parse and check labels.npz bytes: the three arrays, uint8 (masks 0/1), shape OCC3D_DIMS, labels 0..17."""
    try:
        z = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
        raise OccLabelError(f"{where}: not a readable .npz ({e})") from None
    arrays = {}
    with z:
        for k in LABEL_ARRAYS:
            if k not in z.files:
                raise OccLabelError(f"{where}: no array {k!r} (has {sorted(z.files)}; Occ3D labels.npz holds "
                                    f"{', '.join(LABEL_ARRAYS)})")
            try:
                a = z[k]
            except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
                raise OccLabelError(f"{where}: field {k!r} unreadable ({e})") from None
            if a.shape != OCC3D_DIMS:
                raise OccLabelError(f"{where}: field {k!r} has shape {a.shape}, expected {OCC3D_DIMS}")
            if a.dtype != np.uint8:
                raise OccLabelError(f"{where}: field {k!r} has dtype {a.dtype}, expected uint8")
            arrays[k] = a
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
