"""Camera files of a placeholder world with nuScenes' bytes per image (``visionpad synth --placeholder-images real``):
what start-up, verification, prep and loading cost at trainval's real sizes, without rendering 1.2 M images.

Every camera file is one of ``POOL`` distinct JPEG encodings of a width x height pattern at quality ``QUALITY``
(a smooth colour field plus band-limited texture, tuned to ``~150 KB`` at 1600x900, the middle of nuScenes' 100-250
KB per camera image; its decode costs what a real image's does), with the file's own sample_data token in a JPEG
comment segment after the SOI marker, so every file has its own bytes and sha256. Choosing an encoding per file is
a hash of the token, so a world is the same on every machine. LiDAR files stay the shared placeholder scan."""

from __future__ import annotations

import hashlib
from functools import lru_cache

import cv2
import numpy as np

POOL = 32                  # distinct encodings: enough that consecutive frames differ in the decoder's work
QUALITY = 90               # nuScenes' camera JPEGs are of about this quality
TEXTURE_AMPLITUDE = 15.0   # grey levels of the band-limited texture: ~150 KB at 1600x900 and quality 90
TEXTURE_CELLS = 100        # texture cells across the width (a feature about 16 px wide at 1600)
FIELD_CELLS = 12           # colour-field cells across the width
FIELD_AMPLITUDE = 60.0     # grey levels of the colour field around mid-grey


def pattern(seed: int, width: int, height: int) -> np.ndarray:
    """uint8 [height, width, 3]: a smooth colour field plus band-limited texture, the same for the same seed."""
    r = np.random.default_rng(seed)

    def upsampled(cells: np.ndarray) -> np.ndarray:
        return cv2.resize(cells.astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)

    def shape(cells_x: int) -> tuple[int, int, int]:
        return max(2, cells_x * height // width), cells_x, 3

    img = (128 + FIELD_AMPLITUDE * upsampled(r.uniform(-1, 1, shape(FIELD_CELLS)))
           + TEXTURE_AMPLITUDE * upsampled(r.normal(0, 1, shape(TEXTURE_CELLS))))
    return np.clip(img, 0, 255).astype(np.uint8)


@lru_cache(maxsize=4)
def pool(width: int, height: int) -> tuple[bytes, ...]:
    """The ``POOL`` encodings of one image size (made once per process: ~25 ms each at 1600x900)."""
    return tuple(cv2.imencode(".jpg", pattern(i, width, height), [cv2.IMWRITE_JPEG_QUALITY, QUALITY])[1].tobytes()
                 for i in range(POOL))


def with_comment(jpeg: bytes, text: bytes) -> bytes:
    """``jpeg`` with a COM segment holding ``text`` right after its SOI marker (decoders skip comments)."""
    if len(text) > 65533:
        raise ValueError("a JPEG comment holds at most 65,533 bytes")
    return jpeg[:2] + b"\xff\xfe" + (len(text) + 2).to_bytes(2, "big") + text + jpeg[2:]


def camera_file(token: str, width: int, height: int) -> bytes:
    """The placeholder bytes of the camera file of sample_data ``token``."""
    k = int.from_bytes(hashlib.sha256(token.encode()).digest()[:4], "big") % POOL
    return with_comment(pool(width, height)[k], token.encode())
