"""Cheap structural JPEG checks (no full decode) and optional resizing."""

from __future__ import annotations

import cv2
import numpy as np

from visionpad.geometry.camera import scale_K
from visionpad.jpeg_header import MAX_IMAGE_PIXELS, jpeg_size

RESIZE_JPEG_QUALITY = 95


def check_jpeg(data: bytes, width: int, height: int, decode: bool) -> str | None:
    """None when ``data`` is a usable JPEG of ``width x height`` (0 = unknown), else the reason."""
    try:
        w, h = jpeg_size(data)
    except ValueError as e:
        return str(e)
    if width > 0 and height > 0 and (w, h) != (width, height):
        return f"size {w}x{h} differs from sample_data {width}x{height}"
    if w * h > MAX_IMAGE_PIXELS:
        return f"size {w}x{h} is more than the {MAX_IMAGE_PIXELS} pixels a reader decodes"
    if decode:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None or img.shape[:2] != (h, w):
            return "undecodable JPEG data"
    return None


def resize_jpeg(data: bytes, K: np.ndarray, width: int, height: int) -> tuple[bytes, np.ndarray]:
    """Decode, resize to ``width x height`` (pixel-area), re-encode; K adjusted with scale_K."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("undecodable JPEG data")
    h0, w0 = img.shape[:2]
    out = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    ok, enc = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, RESIZE_JPEG_QUALITY])
    if not ok:
        raise ValueError("JPEG re-encode failed")
    return enc.tobytes(), scale_K(K, width / w0, height / h0)
