"""The ground truth of one sample on a canvas: every model channel (``classes.MAP_CLASSES``) and UniAD's thing masks
after its overlap filter, drawn by one of ``MASK_RULES``:

* ``published`` (the default): the public protocols' own masks (``map.published``): BEVFusion's six channels and
  UniAD's drivable area as the devkit's ``get_map_mask`` draws them, UniAD's thing classes (and the model's
  ``ped_crossing_edge`` and ``contour`` channels) as UniAD's ``preprocess_map`` draws them;
* ``centre-inside``: the exact geometric rule (``map.raster``): a cell is in a polygon when its centre is, on a line
  when its centre lies within one cell of it; about one cell thinner per edge than the published masks (measured
  in benchmarks/results/map.md), unchanged under BEV rotations, shared by no published number.
"""

from __future__ import annotations

import numpy as np

from visionpad.map.canvas import Canvas
from visionpad.map.classes import (BEVFUSION_CLASSES, CHANNEL_LAYERS, LINE_WIDTH_CELLS, MAP_CLASSES,
                                   UNIAD_FILTER_EXTRA_CELLS, UNIAD_THINGS)
from visionpad.map.raster import rasterize

MASK_RULES = ("published", "centre-inside")


def _layers(elements, layers) -> list:
    return [e for e in elements if e.layer in layers]


def _check(rule: str) -> None:
    if rule not in MASK_RULES:
        raise ValueError(f"map mask rule must be one of {', '.join(MASK_RULES)}, got {rule!r}")


def _published(elements, canvas: Canvas) -> tuple[np.ndarray, np.ndarray]:
    """(channels [K, X, Y], UniAD's filtered things [3, X, Y]) of the published rule; UniAD's vectors re-sampled
    once and each of its thin masks drawn once (the model's crossing-edge and contour channels are those masks)."""
    from visionpad.map.published import (UNIAD_CONTOUR_INSET_M, UNIAD_FILTER_EXTRA, UNIAD_LINE_THICKNESS, devkit_lines,
                                         devkit_polygons, draw_uniad, uniad_clipped_lines, uniad_polylines)

    insets = {"contour": UNIAD_CONTOUR_INSET_M}
    polylines = [uniad_polylines(uniad_clipped_lines(_layers(elements, CHANNEL_LAYERS[c]), canvas, insets.get(c, 0.0)),
                                 canvas) for c in UNIAD_THINGS]
    thin = np.stack([draw_uniad(p, canvas) for p in polylines])
    out = {c: devkit_polygons(_layers(elements, CHANNEL_LAYERS[c]), canvas) for c in BEVFUSION_CLASSES if c != "divider"}
    out["divider"] = devkit_lines(_layers(elements, CHANNEL_LAYERS["divider"]), canvas)   # BEVFusion's, not UniAD's
    out.update({c: thin[k] for k, c in enumerate(UNIAD_THINGS) if c != "divider"})
    wide = [None] + [draw_uniad(p, canvas, UNIAD_LINE_THICKNESS + UNIAD_FILTER_EXTRA) != 0 for p in polylines[1:]]
    return np.stack([out[c] for c in MAP_CLASSES]), _overlap_filter(thin.copy(), wide)


def _overlap_filter(masks: np.ndarray, wide: list) -> np.ndarray:
    for c in range(len(UNIAD_THINGS) - 1, 0, -1):  # the first class clears nothing: its wide mask is not needed
        masks[:c, wide[c]] = 0
    return masks


def sample_targets(elements, canvas: Canvas, rule: str = "published") -> tuple[np.ndarray, np.ndarray]:
    """(:func:`channel_masks`, :func:`uniad_thing_masks`) of one sample, each shared piece drawn once."""
    _check(rule)
    if rule == "published":
        return _published(elements, canvas)
    ch = channel_masks(elements, canvas, rule)
    return ch, uniad_thing_masks(elements, canvas, ch, rule)


def channel_masks(elements, canvas: Canvas, rule: str = "published") -> np.ndarray:
    """uint8 [K, X, Y] of the elements (already in the canvas's frame), one per ``MAP_CLASSES`` channel."""
    _check(rule)
    if rule == "centre-inside":
        return np.stack([rasterize(elements, canvas, CHANNEL_LAYERS[c], LINE_WIDTH_CELLS) for c in MAP_CLASSES])
    return _published(elements, canvas)[0]


def uniad_thing_masks(elements, canvas: Canvas, channels: np.ndarray | None = None,
                      rule: str = "published") -> np.ndarray:
    """uint8 [3, X, Y]: UniAD's ``divider, ped_crossing_edge, contour`` masks after its overlap filter: from the last
    class to the first, every lower class is cleared where this class, drawn ``UNIAD_FILTER_EXTRA_CELLS`` wider,
    lies (``preprocess_map`` / ``overlap_filter`` of OpenDriveLab/UniAD). ``channels``: this sample's
    :func:`channel_masks` of the same rule, whose thing channels are then not drawn again (``centre-inside``; under
    ``published`` UniAD's divider is its own re-sampled drawing, not BEVFusion's)."""
    _check(rule)
    if rule == "published":
        return _published(elements, canvas)[1]
    if channels is None:
        masks = np.stack([rasterize(elements, canvas, CHANNEL_LAYERS[c], LINE_WIDTH_CELLS) for c in UNIAD_THINGS])
    else:
        masks = channels[[MAP_CLASSES.index(c) for c in UNIAD_THINGS]].copy()
    wide = [None] + [rasterize(elements, canvas, CHANNEL_LAYERS[c], LINE_WIDTH_CELLS + UNIAD_FILTER_EXTRA_CELLS)
                     != 0 for c in UNIAD_THINGS[1:]]
    return _overlap_filter(masks, wide)
