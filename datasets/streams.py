"""Training streams: the shard folders one run trains on together, each with its share of an epoch.

A stream is written on the command line as ``--shards PATH`` or ``--shards PATH:REPEAT`` (repeatable), or given
as a mixture file ``--shards MIX.json``::

    {"streams": [{"shards": "runs/nusc"},
                 {"shards": "runs/ring8", "repeat": 0.25, "subset": 0.5, "split": "all",
                  "cameras": ["CAMERA_0", "CAMERA_1"]}]}

(paths relative to the file's folder). A stream's epoch share is, in the manner of MosaicML Streaming's streams,
either ``repeat`` (the stream's samples times this factor: 0.25 a quarter of them, 2 each twice) or ``proportion``
(this share of the epoch, whose length is the sum of the streams' samples); every stream of a run uses the same one
of the two. ``subset``, ``split`` and ``cameras`` default to the run's ``subset``, ``train_split`` and ``cameras``.

One stream with repeat 1 is the plain dataset of that folder, sample for sample.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

STREAM_KEYS = ("shards", "repeat", "proportion", "subset", "split", "cameras")
MAX_STREAMS = 64            # a mixture file is read from others' hands: its size is checked before use
MAX_MIXTURE_BYTES = 1 << 20


class StreamError(ValueError):
    """A stream or mixture file that cannot be honoured (one line naming the stream or the file and key)."""


@dataclass(frozen=True)
class StreamSpec:
    source: str                       # a shard folder or URI
    repeat: float | None = None       # the stream's samples per epoch = repeat x its samples (default 1)
    proportion: float | None = None   # or: this share of an epoch of sum-of-streams samples
    subset: float | None = None       # its scene fraction (default: the run's ``subset``)
    split: str | None = None          # its split (default: the run's ``train_split``, resolved for this folder)
    cameras: tuple | None = None      # its cameras (default: the run's ``cameras``)

    @property
    def plain(self) -> bool:
        """Nothing beyond the folder itself: read exactly as a single ``--shards PATH``."""
        return (self.repeat in (None, 1.0) and self.proportion is None and self.subset is None and self.split is None
                and self.cameras is None)

    def describe(self) -> dict:
        return {k: v for k, v in (("shards", self.source), ("repeat", self.repeat), ("proportion", self.proportion),
                                  ("subset", self.subset), ("split", self.split),
                                  ("cameras", list(self.cameras) if self.cameras is not None else None)) if v is not None}


def _share(value, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise StreamError(f"{what}: expected a number > 0, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise StreamError(f"{what}: expected a number > 0, got {value!r}")
    return v


def parse_stream(text: str) -> StreamSpec:
    """``PATH`` or ``PATH:REPEAT`` (a URI's own colon stays part of it: only a last part that is a number is a
    repeat)."""
    head, sep, tail = str(text).rpartition(":")
    if sep and head and "/" not in tail:
        try:
            float(tail)
        except ValueError:
            return StreamSpec(str(text))
        return StreamSpec(head, repeat=_share(tail, f"--shards {text}"))
    return StreamSpec(str(text))


def read_mixture(path) -> list[StreamSpec]:
    """The streams of a mixture file (see the module's docstring)."""
    path = Path(path)
    if path.stat().st_size > MAX_MIXTURE_BYTES:
        raise StreamError(f"{path}: a mixture file of {path.stat().st_size} bytes; expected at most {MAX_MIXTURE_BYTES}")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise StreamError(f"{path}: not a JSON mixture file ({e})") from None
    streams = doc.get("streams") if isinstance(doc, dict) else None
    if not isinstance(streams, list) or not streams or len(streams) > MAX_STREAMS:
        raise StreamError(f"{path}: expected {{\"streams\": [...]}} with 1 to {MAX_STREAMS} streams")
    out = []
    for i, s in enumerate(streams):
        where = f"{path}: streams[{i}]"
        if not isinstance(s, dict) or not isinstance(s.get("shards"), str) or not s["shards"]:
            raise StreamError(f"{where}: expected an object with \"shards\" (a shard folder)")
        unknown = sorted(set(s) - set(STREAM_KEYS))
        if unknown:
            raise StreamError(f"{where}: unknown key {unknown[0]!r} (keys: {', '.join(STREAM_KEYS)})")
        src = s["shards"]
        if "://" not in src and not Path(src).is_absolute():
            src = str(path.parent / src)
        subset = s.get("subset")
        if subset is not None and not (isinstance(subset, (int, float)) and 0 < subset <= 1):
            raise StreamError(f"{where}.subset: expected a fraction in (0, 1], got {subset!r}")
        split = s.get("split")
        if split is not None and not isinstance(split, str):
            raise StreamError(f"{where}.split: expected a split name, got {split!r}")
        cams = s.get("cameras")
        if cams is not None and not (isinstance(cams, list) and cams and all(isinstance(c, str) for c in cams)):
            raise StreamError(f"{where}.cameras: expected a list of camera names, got {cams!r}")
        out.append(StreamSpec(src, repeat=_share(s["repeat"], f"{where}.repeat") if "repeat" in s else None,
                              proportion=_share(s["proportion"], f"{where}.proportion") if "proportion" in s else None,
                              subset=float(subset) if subset is not None else None, split=split,
                              cameras=tuple(cams) if cams is not None else None))
    return out


def as_streams(shards) -> list[StreamSpec]:
    """The streams of a run's ``shards``: a folder (or URI), ``PATH:REPEAT``, a mixture file, a StreamSpec, or a
    list of these (``--shards`` repeated). Checks that every stream gives the same kind of share."""
    items = list(shards) if isinstance(shards, (list, tuple)) else [shards]
    if not items:
        raise StreamError("--shards: expected at least one shard folder")
    out = []
    for it in items:
        if isinstance(it, StreamSpec):
            out.append(it)
        elif str(it).endswith(".json") and Path(str(it)).is_file():
            out += read_mixture(it)
        else:
            out.append(parse_stream(str(it)))
    if len(out) > MAX_STREAMS:
        raise StreamError(f"--shards: {len(out)} streams; expected at most {MAX_STREAMS}")
    if any(s.proportion is not None for s in out) and not all(s.proportion is not None for s in out):
        raise StreamError("--shards: give every stream a proportion, or none (a repeat, default 1)")
    if any(s.proportion is not None and s.repeat is not None for s in out):
        raise StreamError("--shards: a stream has both a repeat and a proportion; give one")
    return out


def epoch_counts(sizes, specs) -> list[int]:
    """Samples each stream contributes to an epoch: round(repeat x its samples), or round(proportion / the
    proportions' sum x all streams' samples); at least one for a stream that has any."""
    total = sum(sizes)
    if specs and specs[0].proportion is not None:
        p = [s.proportion for s in specs]
        want = [q / sum(p) * total for q in p]
    else:
        want = [(s.repeat if s.repeat is not None else 1.0) * n for s, n in zip(specs, sizes)]
    return [max(1, int(round(w))) if n else 0 for w, n in zip(want, sizes)]
