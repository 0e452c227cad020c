"""A JPEG's frame header without decoding it: (width, height) from the SOF segment, with every length checked
before it is read. Shared by the writer (``prep``: checks what it stores) and the readers (``datasets.frames``:
checks what it decodes, so that a file whose header claims a huge image is refused before any allocation).
Hand-written because OpenCV and Pillow read the header only as part of a decode."""

from __future__ import annotations

SOF_MARKERS = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
SOF_MIN_LENGTH = 8   # length (2) + precision (1) + height (2) + width (2) + components (1)
# the largest image a reader decodes: 8192 x 8192 (nuScenes is 1600 x 900, Lyft's largest 1920 x 1080); a frame
# header that claims more is refused before libjpeg allocates the image
MAX_IMAGE_PIXELS = 8192 * 8192


def jpeg_size(data, check_end: bool = True) -> tuple[int, int]:
    """(width, height) from the SOF header; ValueError with the reason if malformed.

    Checks the SOI marker, walks the header segments to the frame header and, with ``check_end``, requires the EOI
    marker at the end (a truncated file has none). Entropy-coded corruption needs a full decode."""
    n = len(data)
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        raise ValueError("not a JPEG (no SOI marker)")
    if check_end and (data[n - 2] != 0xFF or data[n - 1] != 0xD9):
        raise ValueError("truncated (no EOI marker at the end)")
    i = 2
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ValueError(f"corrupt header (expected a marker at byte {i})")
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        seg = (int(data[i + 2]) << 8) | int(data[i + 3])
        if seg < 2 or i + 2 + seg > n:
            raise ValueError(f"corrupt header (segment length {seg} at byte {i})")
        if marker in SOF_MARKERS:
            if seg < SOF_MIN_LENGTH:
                raise ValueError(f"corrupt frame header (length {seg} at byte {i}, at least {SOF_MIN_LENGTH})")
            h = (int(data[i + 5]) << 8) | int(data[i + 6])
            w = (int(data[i + 7]) << 8) | int(data[i + 8])
            return w, h
        if marker == 0xDA:
            break
        i += 2 + seg
    raise ValueError("corrupt header (no frame header before the scan)")


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IHDR_END = 8 + 8 + 13          # signature, IHDR length and type, IHDR data


def image_kind(data) -> str:
    """"png" when ``data`` starts with the PNG signature, else "jpeg" (checked by :func:`jpeg_size`)."""
    return "png" if bytes(data[:8]) == PNG_SIGNATURE else "jpeg"


def png_size(data, check_end: bool = True) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk; ValueError with the reason if malformed. With ``check_end``, the
    IEND chunk must close the file (a truncated file has none)."""
    n = len(data)
    if n < PNG_IHDR_END or bytes(data[:8]) != PNG_SIGNATURE:
        raise ValueError("not a PNG (no signature and IHDR chunk)")
    if bytes(data[12:16]) != b"IHDR" or int.from_bytes(bytes(data[8:12]), "big") != 13:
        raise ValueError("corrupt PNG header (the first chunk is not a 13-byte IHDR)")
    if check_end and (n < PNG_IHDR_END + 12 or bytes(data[n - 8:n - 4]) != b"IEND"):
        raise ValueError("truncated PNG (no IEND chunk at the end)")
    w, h = int.from_bytes(bytes(data[16:20]), "big"), int.from_bytes(bytes(data[20:24]), "big")
    if w == 0 or h == 0:
        raise ValueError(f"corrupt PNG header (size {w}x{h})")
    return w, h
