"""Cheap structural JPEG checks (no full decode) and optional resizing."""

from __future__ import annotations

import cv2
import numpy as np

from visionpad.geometry.camera import scale_K

RESIZE_JPEG_QUALITY = 95
_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from the SOF header; raises ValueError with the reason if malformed.

    Checks the SOI marker, walks the header segments to the frame header, and requires the EOI
    marker at the end (a truncated file has none). Entropy-coded corruption needs a full decode
    (``check_decode``)."""
    n = len(data)
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        raise ValueError("not a JPEG (no SOI marker)")
    if data[-2] != 0xFF or data[-1] != 0xD9:
        raise ValueError("truncated (no EOI marker at the end)")
    i = 2
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ValueError(f"corrupt header (expected a marker at byte {i})")
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        seg = (data[i + 2] << 8) | data[i + 3]
        if seg < 2 or i + 2 + seg > n:
            raise ValueError(f"corrupt header (segment length {seg} at byte {i})")
        if marker in _SOF_MARKERS:
            h = (data[i + 5] << 8) | data[i + 6]
            w = (data[i + 7] << 8) | data[i + 8]
            return w, h
        if marker == 0xDA:
            break
        i += 2 + seg
    raise ValueError("corrupt header (no frame header before the scan)")


def check_jpeg(data: bytes, width: int, height: int, decode: bool) -> str | None:
    """None when ``data`` is a usable JPEG of ``width x height`` (0 = unknown), else the reason."""
    try:
        w, h = jpeg_size(data)
    except ValueError as e:
        return str(e)
    if width > 0 and height > 0 and (w, h) != (width, height):
        return f"size {w}x{h} differs from sample_data {width}x{height}"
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
