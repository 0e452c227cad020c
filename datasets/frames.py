"""Reading one frame (a set of camera images) of a sample: JPEG decode, at a reduced size where the model reads
fewer pixels, the matching intrinsics, and the tensors of a finished sample.

``read_frame`` returns numpy (HWC uint8 images, float64 poses) for the augmentation; ``finish_frame`` and
``relative_frame`` turn an augmented frame into the sample's tensors."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from visionpad.geometry.camera import scale_K
from visionpad.geometry.poses import invert_rigid_np
from visionpad.jpeg_header import MAX_IMAGE_PIXELS, jpeg_size

# Decoding a JPEG at 1/2, 1/4 or 1/8 of its size in the DCT domain (libjpeg's scaled IDCT, through OpenCV)
# skips most of the decode work when the model reads far fewer pixels than the file holds (a 1600x900 nuScenes
# image for a 160x90 input); the reduced image is ceil(w / f) x ceil(h / f).
JPEG_REDUCTIONS = (8, 4, 2, 1)
REDUCED_DECODE_FLAG = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                       8: cv2.IMREAD_REDUCED_COLOR_8}


class ImageDecodeError(RuntimeError):
    pass


def reduction(width: int, height: int, min_size) -> int:
    """The JPEG decode reduction of a ``width`` x ``height`` image: the largest of 1, 2, 4, 8 whose reduced image
    still covers ``min_size`` = (W, H) (1 without one)."""
    if min_size is None:
        return 1
    W, H = min_size
    return next(f for f in JPEG_REDUCTIONS if f == 1 or (-(-width // f) >= W and -(-height // f) >= H))


def _decode(src, r: int, f: int) -> np.ndarray:  # BGR
    """One image, decoded at 1/f. Its bytes must be a JPEG whose frame header says the table's size (at most
    MAX_IMAGE_PIXELS) before libjpeg sees them: OpenCV would decode any format and allocate what a header claims."""
    m = src.meta
    data = src.jpeg(int(m.shard[r]), int(m.row[r]))
    w, h = int(m.width[r]), int(m.height[r])
    try:
        size = jpeg_size(memoryview(data))
    except ValueError as e:
        raise ImageDecodeError(f"image {m.token[r]} in shard {src.shard_name(int(m.shard[r]))}: {e}") from None
    if size != (w, h) or w * h > MAX_IMAGE_PIXELS:
        raise ImageDecodeError(f"image {m.token[r]} in shard {src.shard_name(int(m.shard[r]))}: its JPEG header says "
                               f"{size[0]}x{size[1]}, the table {w}x{h} (at most {MAX_IMAGE_PIXELS} pixels are decoded)")
    img = cv2.imdecode(data, REDUCED_DECODE_FLAG[f])
    if img is None:
        raise ImageDecodeError(f"undecodable image {m.token[r]} in shard {src.shard_name(int(m.shard[r]))}")
    return img


def _images(src, rows, factors, min_size):
    """(RGB uint8 [V, H, W, 3], the per-camera (sx, sy) resize or None): the BGR->RGB conversion writes straight
    into the stacked array (no separate stacking copy). Cameras of different sizes (a Lyft-like rig) are each resized
    to one size first (the mixed-size rule, :func:`common_size`)."""
    imgs = [_decode(src, r, f) for r, f in zip(rows, factors)]
    scales = None
    if any(i.shape != imgs[0].shape for i in imgs):
        W, H = common_size(imgs, min_size)
        scales = [(W / i.shape[1], H / i.shape[0]) for i in imgs]
        imgs = [i if i.shape[:2] == (H, W) else
                cv2.resize(i, (W, H), interpolation=cv2.INTER_AREA if W * H < i.shape[0] * i.shape[1] else
                           cv2.INTER_LINEAR) for i in imgs]
    out = np.empty((len(imgs),) + imgs[0].shape, np.uint8)
    for v, i in enumerate(imgs):
        cv2.cvtColor(i, cv2.COLOR_BGR2RGB, dst=out[v])
    return out, scales


def common_size(images, min_size) -> tuple[int, int]:
    """The mixed-size rule: when a frame's cameras differ in size, every image is resized on its own axes to one
    (W, H), its K scaled to match (``scale_K``, pixel-area convention), so each camera keeps its whole field of view
    and its own intrinsics (a telephoto camera keeps its narrow view, at the common pixel count). (W, H) is
    ``min_size`` (the model's input / render size) when given, else the first (reference) camera's size."""
    if min_size is not None:
        return int(min_size[0]), int(min_size[1])
    return int(images[0].shape[1]), int(images[0].shape[0])


def read_frame(src, rows, min_size=None) -> dict:
    """The images ``rows`` of a ShardSource as numpy: images, K (scaled to any decode reduction and to the
    mixed-size rule), T_ego_cam, T_global_ego, timestamp_us, token."""
    m = src.meta
    factors = [reduction(int(m.width[r]), int(m.height[r]), min_size) for r in rows]
    K = m.K[rows].copy()
    for v, f in enumerate(factors):
        if f > 1:  # libjpeg's scaled IDCT averages f x f blocks: the pixel-area resize of scale_K
            K[v] = scale_K(K[v], 1.0 / f, 1.0 / f)
    images, scales = _images(src, rows, factors, min_size)
    if scales is not None:
        for v, (sx, sy) in enumerate(scales):
            K[v] = scale_K(K[v], sx, sy)
    return {"images": images, "K": K, "T_ego_cam": m.T_ego_cam[rows].copy(),
            "T_global_ego": m.T_global_ego[rows].copy(), "timestamp_us": m.timestamp_us[rows].copy(),
            "token": [str(t) for t in m.token[rows]], "channel": [str(c) for c in m.channel[rows]]}


def finish_frame(f: dict) -> dict:
    """An augmented numpy frame as tensors: images [V,3,H,W] float32 in [0, 1] (a view of HWC memory; collate makes
    it contiguous), K [V,3,3] and T_ego_cam [V,4,4] float32, T_global_ego float64, timestamp_us int64, token and
    channel (lists of V names)."""
    x = f["images"] if isinstance(f["images"], np.ndarray) else np.stack(f["images"])
    # numpy, single-threaded: torch's intra-op pool made this 10x slower on a loaded 2-core machine
    x = x.astype(np.float32)
    x *= np.float32(1.0 / 255.0)
    return {"images": torch.from_numpy(x).permute(0, 3, 1, 2),
            "K": torch.from_numpy(f["K"].astype(np.float32)),
            "T_ego_cam": torch.from_numpy(f["T_ego_cam"].astype(np.float32)),
            "T_global_ego": torch.from_numpy(f["T_global_ego"]),
            "timestamp_us": torch.from_numpy(f["timestamp_us"].astype(np.int64)),
            "token": f["token"], "channel": f["channel"]}


def relative_frame(a: dict, cur: dict) -> dict:
    """An adjacent or historical frame's fields plus its relation to the current frame, per camera: T_camadj_cam,
    T_egoadj_ego [V,4,4], dt_s [V] (seconds, adjacent minus current), valid [V]."""
    f = finish_frame(a)
    Tg_c = cur["T_global_ego"] @ cur["T_ego_cam"]
    Tg_a = a["T_global_ego"] @ a["T_ego_cam"]
    f["T_camadj_cam"] = torch.from_numpy((invert_rigid_np(Tg_a) @ Tg_c).astype(np.float32))
    f["T_egoadj_ego"] = torch.from_numpy((invert_rigid_np(a["T_global_ego"]) @ cur["T_global_ego"]).astype(np.float32))
    f["dt_s"] = torch.from_numpy(((a["timestamp_us"] - cur["timestamp_us"]) / 1e6).astype(np.float32))
    f["valid"] = torch.from_numpy(a["valid"])
    return f
