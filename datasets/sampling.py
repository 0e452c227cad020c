"""Which camera images form a sample: pure functions of the shards' camera metadata (``CameraMeta``) and the
dataset's arguments, in the manner of ``partition``.

* :func:`channel_order`: the cameras of a sample, nuScenes order first;
* :func:`chain_links`: each image's prev / next row along its camera's chain (-1 where there is none);
* :func:`current_frames`: the samples' current images ``[S, V]`` (key frames, or every sweep of the first camera
  with the other cameras' nearest images), ordered by scene name then time;
* :func:`walk`: ``o`` steps along each camera's chain, never across a scene or a gap longer than ``max_gap_us``
  (:func:`auto_max_gap_us` by default).
"""

from __future__ import annotations

import numpy as np

from visionpad import conventions
from visionpad.conventions import camera_order

ANCHORS = ("keyframes", "sweeps")
DEFAULT_MAX_GAP_US = 200_000  # per chain step: 50/100 ms normally, 150 ms over one dropped frame
# key-frame-only data (Lyft, ~5 Hz, no sweeps): adjacent frames are the neighbouring key frames, up to this many
# times the median gap between consecutive images of a camera (200 ms -> 300 ms: trigger jitter passes, a missing
# key frame does not)
KEYFRAME_ONLY_GAP_FACTOR = 1.5


channel_order = camera_order  # the cameras of a sample (``visionpad.conventions.camera_order``)


def select_cameras(present: list[str], cameras, source: str = "shards") -> list[str]:
    """``present`` (in camera order) or the ``cameras`` of them, in that order; ValueError naming the ones the
    shards lack."""
    chosen, unknown = conventions.select_cameras(present, cameras)
    if unknown:
        raise ValueError(f"cameras: {', '.join(unknown)} not in {source} (its cameras: {', '.join(present)})")
    return chosen


def auto_max_gap_us(meta) -> int:
    """The default longest chain step: DEFAULT_MAX_GAP_US where the shards hold sweeps; for key-frame-only shards
    KEYFRAME_ONLY_GAP_FACTOR x the median gap between consecutive images of a camera."""
    if not len(meta.is_key_frame) or not bool(np.all(meta.is_key_frame)):
        return DEFAULT_MAX_GAP_US
    has = meta.next_row >= 0
    gaps = meta.timestamp_us[meta.next_row[has]] - meta.timestamp_us[has]
    return int(round(KEYFRAME_ONLY_GAP_FACTOR * float(np.median(gaps)))) if len(gaps) else DEFAULT_MAX_GAP_US


def chain_links(token: np.ndarray, prev: np.ndarray, nxt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(prev_row [R], next_row [R]) int64: the row of each image's prev / next token, -1 where it has none or the
    token is not among the rows."""
    row_of = {t: i for i, t in enumerate(token)}
    link = lambda toks: np.array([row_of.get(t, -1) if t else -1 for t in toks], np.int64)
    return link(prev), link(nxt)


def current_frames(meta, scene_tokens, channels, anchor: str, max_gap_us: int) -> np.ndarray:
    """[S, V] int64 rows of every complete current frame of ``scene_tokens``, ordered by (scene name, time).

    ``keyframes``: the V images of each key frame (sample). ``sweeps``: every image of ``channels[0]``, with each
    other camera's image nearest in time when it is within ``max_gap_us`` (a frame missing a camera is left out)."""
    if anchor not in ANCHORS:
        raise ValueError(f"anchor must be one of {ANCHORS}, got {anchor!r}")
    V = len(channels)
    ch_idx = {c: i for i, c in enumerate(channels)}
    keep_scene = np.isin(meta.scene, list(scene_tokens))
    groups = {}
    if anchor == "keyframes":
        for r in np.nonzero(keep_scene & meta.is_key_frame & np.isin(meta.channel, list(channels)))[0]:
            groups.setdefault(meta.sample[r], [-1] * V)[ch_idx[meta.channel[r]]] = r
    else:
        for sc in scene_tokens:
            rows = np.nonzero(meta.scene == sc)[0]
            by_ch = {c: rows[meta.channel[rows] == c] for c in channels}
            for r in by_ch[channels[0]]:
                g = [r]
                for c in channels[1:]:
                    cand = by_ch[c]
                    j = cand[np.argmin(np.abs(meta.timestamp_us[cand] - meta.timestamp_us[r]))] if len(cand) else -1
                    g.append(j if j >= 0 and abs(meta.timestamp_us[j] - meta.timestamp_us[r]) <= max_gap_us else -1)
                groups[meta.token[r]] = g
    cur = np.array([g for g in groups.values() if min(g) >= 0], np.int64).reshape(-1, V)
    if not len(cur):
        return cur
    return cur[np.lexsort((meta.timestamp_us[cur[:, 0]], meta.scene_name[cur[:, 0]]))]


def walk(meta, links: np.ndarray, cur: np.ndarray, steps: int, max_gap_us: int, stand_in: bool = False):
    """(rows, reached) ``steps`` steps along ``links`` (a camera's next links for steps > 0, prev links for
    steps < 0, from :func:`chain_links`) from rows ``cur`` (any shape), never across a scene or a gap longer than
    ``max_gap_us``. Rows not reached are -1, or with ``stand_in`` the last row the walk reached (the oldest
    available frame; ``cur`` itself when not one step exists); ``reached`` is bool of ``cur``'s shape."""
    r = cur.copy()
    ok = np.ones_like(r, bool)
    for _ in range(abs(steps)):
        nr = np.where(ok, links[np.maximum(r, 0)], -1)
        ok &= nr >= 0
        gap = np.abs(meta.timestamp_us[np.maximum(nr, 0)] - meta.timestamp_us[np.maximum(r, 0)])
        ok &= gap <= max_gap_us
        ok &= meta.scene[np.maximum(nr, 0)] == meta.scene[np.maximum(r, 0)]
        r = np.where(ok, nr, r if stand_in else -1)
    return r, ok
