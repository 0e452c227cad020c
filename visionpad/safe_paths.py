"""Names that come from someone else's files (tokens, channels, scene names, map locations, shard file names, the
file names of a dataroot's tables) before they become paths: one pattern for names, one rule for relative file
names, and output paths that provably stay under their folder. Pure string and path functions; nothing here reads
or writes a file.

Why here and not a library: pathlib and os.path resolve names but do not refuse them; the rule "one component, no
separator, no leading dot" and "relative, no '..' after normalisation" is the toolkit's own contract."""

from __future__ import annotations

import os
import posixpath
import re
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

# A name that becomes one path component (tokens: 32 hex digits in nuScenes, 64 in Lyft; channels: CAM_FRONT,
# CAMERA_0; scene names; locations: singapore-onenorth, 'Palo Alto'): refused for what makes a component unsafe, a
# separator ('/' or '\\'), NUL or another control character, a leading '.' ('..', '.', hidden files), or more than
# 128 characters; spaces and non-ASCII letters are names like any other. One RE2 / Python pattern (pyarrow's compute
# functions take it too).
NAME_PATTERN = r"[^./\\\x00-\x1f\x7f][^/\\\x00-\x1f\x7f]{0,127}"
_NAME = re.compile(NAME_PATTERN)


class UnsafeName(ValueError):
    """A name from a file that would leave its folder (or is no name at all)."""


def is_name(value) -> bool:
    """Whether ``value`` is one safe path component (``NAME_PATTERN``)."""
    return isinstance(value, str) and bool(_NAME.fullmatch(value))


def check_name(value, what: str) -> str:
    """``value`` when it is one safe path component (:func:`is_name`), else UnsafeName naming ``what``."""
    if not is_name(value):
        raise UnsafeName(f"{what}: {value!r:.80} is not a name: a path separator, a leading '.', NUL, a control "
                         "character or more than 128 characters: refused, it could name a path outside its folder")
    return value


def relative_file(name, what: str) -> str:
    """A file name of a dataroot's table (``samples/CAM_FRONT/x.jpg``): relative, without '..' after normalising,
    without NUL; else UnsafeName naming ``what`` (symlinks inside the root are not followed here: a dataroot may keep
    its folders on other disks)."""
    if not isinstance(name, str) or not name or "\x00" in name or "\\" in name:
        raise UnsafeName(f"{what}: file name {name!r:.120} is not a relative path")
    norm = posixpath.normpath(name)
    if name.startswith("/") or os.path.isabs(name) or norm == ".." or norm.startswith("../") or norm == ".":
        raise UnsafeName(f"{what}: file name {name!r:.120} is absolute or leaves the dataroot: refused")
    return name


def safe_child(folder: Path | str, *parts: str, suffix: str = "") -> Path:
    """``folder/part/.../part<suffix>`` with every part a safe name (:func:`check_name`) and the result, resolved,
    inside ``folder`` resolved (an output path built from names in someone else's files)."""
    folder = Path(folder)
    for p in parts:
        check_name(p, f"output path under {folder}")
    path = folder.joinpath(*parts[:-1], parts[-1] + suffix) if parts else folder
    root = folder.resolve()
    if not path.resolve().is_relative_to(root):
        raise UnsafeName(f"output path {path} resolves outside {folder}: refused")
    return path


def redact(uri: str) -> str:
    """A URI without its query string and password (``s3://b/p?secret_key=...`` -> ``s3://b/p?<redacted>``), for
    logs, errors and files; anything that is not a URI is returned as it is."""
    s = str(uri)
    if "://" not in s:
        return s
    parts = urlsplit(s)
    netloc = parts.netloc
    if "@" in netloc:
        netloc = "<redacted>@" + netloc.rsplit("@", 1)[1]
    return urlunsplit((parts.scheme, netloc, parts.path, "<redacted>" if parts.query else "", parts.fragment))


_URI = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*://[^\s'\"<>]+")


# C0 controls but tab and newline, DEL and C1: a terminal acts on them (ESC [ ... moves the cursor, clears the screen,
# retitles the window), so text from others' files is shown with them escaped
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def redact_text(text: str) -> str:
    """``text`` with every URI in it redacted (:func:`redact`) and terminal control characters escaped (``\\x1b``):
    the one filter of everything the command line prints from a message or a file (its error lines, log lines and
    summaries), so that a credential given in a URI is never shown and a string from someone else's file cannot
    drive the terminal, whichever message carries them."""
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group(0)):02x}", _URI.sub(lambda m: redact(m.group(0)), str(text)))
