"""Cheap structural image checks (no full decode), and the conversions prep applies: resizing, PNG -> JPEG and
undistortion. Shards hold JPEG only, so that every reader keeps libjpeg's reduced-size decode and the header check
before any allocation (``datasets.frames``)."""

from __future__ import annotations

import cv2
import numpy as np

from visionpad.geometry.camera import scale_K
from visionpad.jpeg_header import MAX_IMAGE_PIXELS, image_kind, jpeg_size, png_size

# every image prep encodes (resized, PNG sources, undistorted) is stored as JPEG at this quality: the loader's
# reduced-size decode needs JPEG (its fidelity to a PNG source: benchmarks/results/data.md#rigs)
JPEG_QUALITY = 95


def check_image(data, width: int, height: int, decode: bool) -> tuple[str | None, str]:
    """(None when ``data`` is a usable JPEG or PNG of ``width x height`` (0 = unknown), else the reason; its kind)."""
    kind = image_kind(data)
    try:
        w, h = png_size(data) if kind == "png" else jpeg_size(data)
    except ValueError as e:
        return str(e), kind
    if width > 0 and height > 0 and (w, h) != (width, height):
        return f"size {w}x{h} differs from sample_data {width}x{height}", kind
    if w * h > MAX_IMAGE_PIXELS:
        return f"size {w}x{h} is more than the {MAX_IMAGE_PIXELS} pixels a reader decodes", kind
    if decode and kind == "jpeg":
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None or img.shape[:2] != (h, w):
            return "undecodable JPEG data", kind
    return None, kind


def convert(data, K: np.ndarray, size: tuple[int, int] | None, distortion=(), quality: int = JPEG_QUALITY):
    """(JPEG bytes, K [3, 3], (w, h)) of an image decoded from ``data`` (JPEG or PNG), undistorted with the OpenCV
    ``distortion`` coefficients when given (onto the same K: straight lines come out straight, pixels whose source
    lies outside the image are black), resized to ``size`` (pixel-area; K with scale_K) when given. ValueError
    when it does not decode."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("undecodable image data")
    if len(distortion):
        img = cv2.undistort(img, K, np.asarray(distortion, np.float64), newCameraMatrix=K)
    h0, w0 = img.shape[:2]
    if size is not None:
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        K = scale_K(K, size[0] / w0, size[1] / h0)
    ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG re-encode failed")
    return enc.tobytes(), K, (img.shape[1], img.shape[0])

