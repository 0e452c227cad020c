"""The surfaces a stranger's files reach, each as (a Hypothesis strategy of hostile inputs built from a clean file,
the reading command, the errors it may end in). A case passes when the command succeeds or raises one of the
surface's own errors (the one-line refusals the CLI prints); anything else (another exception, a hang past
``CASE_SECONDS``) is a finding. Shared by tests/security/test_fuzz.py (a fixed seed and budget) and benchmarks/fuzz.py
(a longer budget, counting what it tried)."""

from __future__ import annotations

import io
import json
import signal
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

CASE_SECONDS = 60  # a case that runs longer is a hang

# JSON values a hostile file may put anywhere: every type, huge and negative numbers, path-like and control strings
HOSTILE_STRINGS = st.sampled_from(["", "..", "../x", "/etc/passwd", "a/b", "x\x00y", "\x1b[2J", "Palo Alto", "n" * 300,
                                   "shard-00000", "NaN", "1e999", "scene-0001"])
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**63), st.floats(allow_nan=True),
                    HOSTILE_STRINGS, st.text(max_size=20))
JSON = st.recursive(SCALARS, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                    st.dictionaries(st.text(max_size=8), kids, max_size=4)),
                    max_leaves=12)


class Hang(Exception):
    pass


@contextmanager
def time_limit(seconds: int = CASE_SECONDS):
    def on_alarm(signum, frame):
        raise Hang(f"ran past {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _paths(obj, prefix=()):
    """Every (path of keys / indices) to a value of a JSON object."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, (*prefix, i))


def _set(obj, path, value):
    if not path:
        return value
    out = obj
    for k in path[:-1]:
        out = out[k]
    out[path[-1]] = value
    return obj


@st.composite
def mutated_json(draw, clean):
    """``clean`` with one to three of its values (anywhere in it) replaced by hostile JSON, or removed."""
    obj = json.loads(json.dumps(clean))
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(obj))
        path = draw(st.sampled_from(paths))
        if path and draw(st.booleans()) and isinstance(obj, dict):
            parent = obj
            for k in path[:-1]:
                parent = parent[k]
            if isinstance(parent, dict):
                parent.pop(path[-1], None)
                continue
        obj = _set(obj, path, draw(JSON))
    return obj


@st.composite
def mutated_bytes(draw, clean: bytes, head: int | None = None):
    """``clean`` with bytes flipped (within its first ``head`` bytes where given), a stretch cut out, or truncated."""
    b = bytearray(clean)
    span = min(len(b), head or len(b))
    kind = draw(st.sampled_from(["flip", "cut", "truncate", "insert"]))
    if kind == "flip":
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, span - 1))
            b[i] = draw(st.integers(0, 255))
    elif kind == "cut":
        i = draw(st.integers(0, span - 1))
        del b[i:i + draw(st.integers(1, 64))]
    elif kind == "truncate":
        del b[draw(st.integers(0, len(b) - 1)):]
    else:
        i = draw(st.integers(0, span))
        b[i:i] = draw(st.binary(min_size=1, max_size=16))
    return bytes(b)


def npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def zip_members(data: bytes) -> list[str]:
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            return z.namelist()
    except zipfile.BadZipFile:
        return []


def write(path: Path, data) -> Path:
    Path(path).write_bytes(data if isinstance(data, bytes) else json.dumps(data).encode())
    return Path(path)
