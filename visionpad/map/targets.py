"""The ground truth of one sample on a canvas: every model channel (``classes.MAP_CLASSES``) and UniAD's thing masks
after its overlap filter."""

from __future__ import annotations

import numpy as np

from visionpad.map.canvas import Canvas
from visionpad.map.classes import (CHANNEL_LAYERS, LINE_WIDTH_CELLS, MAP_CLASSES, UNIAD_FILTER_EXTRA_CELLS,
                                   UNIAD_THINGS)
from visionpad.map.raster import rasterize


def channel_masks(elements, canvas: Canvas) -> np.ndarray:
    """uint8 [K, X, Y] of the elements (already in the canvas's frame), one per ``MAP_CLASSES`` channel."""
    return np.stack([rasterize(elements, canvas, CHANNEL_LAYERS[c], LINE_WIDTH_CELLS) for c in MAP_CLASSES])


def uniad_thing_masks(elements, canvas: Canvas, channels: np.ndarray | None = None) -> np.ndarray:
    """uint8 [3, X, Y]: UniAD's ``divider, ped_crossing_edge, contour`` masks after its overlap filter: from the last
    class to the first, every lower class is cleared where this class, drawn ``UNIAD_FILTER_EXTRA_CELLS`` wider,
    lies (``preprocess_map`` / ``overlap_filter`` of OpenDriveLab/UniAD). ``channels``: this sample's
    :func:`channel_masks`, whose thing channels are then not drawn again."""
    if channels is None:
        masks = np.stack([rasterize(elements, canvas, CHANNEL_LAYERS[c], LINE_WIDTH_CELLS) for c in UNIAD_THINGS])
    else:
        masks = channels[[MAP_CLASSES.index(c) for c in UNIAD_THINGS]].copy()
    for c in range(len(UNIAD_THINGS) - 1, 0, -1):  # the first class clears nothing: its wide mask is not needed
        wide = rasterize(elements, canvas, CHANNEL_LAYERS[UNIAD_THINGS[c]],
                         LINE_WIDTH_CELLS + UNIAD_FILTER_EXTRA_CELLS) != 0
        masks[:c, wide] = 0
    return masks
