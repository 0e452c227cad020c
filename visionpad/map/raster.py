"""Map vectors -> BEV masks by the exact rule (``map_masks=centre-inside``), and the vector type every rule draws.

The rule is exact and the same for every canvas: a cell belongs to a polygon when its *centre* lies inside it
(even-odd over the element's rings, so holes are holes), and to a line ``width`` cells wide when its centre lies
within ``width / 2`` cells of the polyline. Hand-written (numpy scanlines and point-to-segment distances) because
OpenCV's ``fillPoly`` / ``polylines`` fill every cell an edge touches. That wider drawing is what the public
protocols use, and it is the default (``map.published``): measured on the synthetic world (benchmarks/results/map.md),
the exact masks are thinner, stop lines less than half the published area. :func:`reference_mask` is the
obviously-correct shapely oracle of the tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from visionpad.map.canvas import Canvas
from visionpad.map.classes import LINE_KINDS


@dataclass(frozen=True)
class MapElement:
    """One map record's geometry in some frame: ``layer``, the devkit record ``token``, ``rings`` (float [P, 2]
    metres each): a polygon's exterior then its holes, or one polyline."""

    layer: str
    token: str
    rings: tuple

    @property
    def is_line(self) -> bool:
        return self.layer in LINE_KINDS


def transform_elements(elements, T: np.ndarray) -> list:
    """Elements mapped by the planar part of ``T`` (4x4 or 3x3 homogeneous: x, y rows and columns and the
    translation), e.g. ``T_ref_mapref`` from the stored frame into an (augmented) reference frame."""
    T = np.asarray(T, np.float64)
    A, t = (T[:2, :2], T[:2, 3]) if T.shape == (4, 4) else (T[:2, :2], T[:2, 2])
    return [MapElement(e.layer, e.token, tuple(np.asarray(r, np.float64) @ A.T + t for r in e.rings)) for e in elements]


def fill_polygon(mask: np.ndarray, canvas: Canvas, rings) -> np.ndarray:
    """Set the cells of ``mask`` [X, Y] whose centre lies inside ``rings`` (even-odd: exterior and holes)."""
    edges = []
    for r in rings:
        c = canvas.to_cells(np.asarray(r, np.float64))
        if len(c) >= 3:
            edges.append(np.stack([c, np.roll(c, -1, 0)], 1))          # [E, 2 (end), 2 (i, j)]
    if not edges:
        return mask
    e = np.concatenate(edges)
    X, Y = mask.shape
    lo, hi = int(np.ceil(e[..., 0].min())), int(np.floor(e[..., 0].max()))
    rows = np.arange(max(lo, 0), min(hi, X - 1) + 1)
    if not len(rows):
        return mask
    i0, j0, i1, j1 = e[:, 0, 0], e[:, 0, 1], e[:, 1, 0], e[:, 1, 1]
    r = rows[:, None].astype(np.float64)
    # half-open in i so a vertex on a row is counted once; horizontal edges never cross
    cross = (np.minimum(i0, i1) <= r) & (r < np.maximum(i0, i1))     # [R, E]
    with np.errstate(divide="ignore", invalid="ignore"):
        jx = np.where(cross, j0 + (r - i0) * (j1 - j0) / (i1 - i0), np.inf)
    jx.sort(1)
    n = cross.sum(1)                                                 # even per row for closed rings
    diff = np.zeros((len(rows), Y + 1), np.int32)
    for k in range(0, int(n.max(initial=0)), 2):
        ok = k + 1 < n
        a = np.clip(np.ceil(jx[ok, k]), 0, Y).astype(np.int64)       # first centre >= a
        b = np.clip(np.ceil(jx[ok, k + 1]), 0, Y).astype(np.int64)   # first centre >= b (exclusive)
        rr = np.nonzero(ok)[0]
        np.add.at(diff, (rr, a), 1)
        np.add.at(diff, (rr, b), -1)
    mask[rows] |= (np.cumsum(diff[:, :Y], 1) > 0).astype(mask.dtype)
    return mask


def draw_polygons(mask: np.ndarray, canvas: Canvas, elements) -> np.ndarray:
    """Set the cells of ``mask`` [X, Y] inside any polygon of ``elements``."""
    for e in elements:
        fill_polygon(mask, canvas, e.rings)
    return mask


def draw_lines(mask: np.ndarray, canvas: Canvas, elements, width: float) -> np.ndarray:
    """Set the cells of ``mask`` [X, Y] whose centre lies within ``width / 2`` cells of a polyline of ``elements``."""
    X, Y = mask.shape
    h = width / 2
    for e in elements:
        for ring in e.rings:
            c = canvas.to_cells(np.asarray(ring, np.float64))
            for p, q in zip(c[:-1], c[1:]):
                i_lo, i_hi = max(int(np.ceil(min(p[0], q[0]) - h)), 0), min(int(np.floor(max(p[0], q[0]) + h)), X - 1)
                j_lo, j_hi = max(int(np.ceil(min(p[1], q[1]) - h)), 0), min(int(np.floor(max(p[1], q[1]) + h)), Y - 1)
                if i_lo > i_hi or j_lo > j_hi:
                    continue
                ii, jj = np.meshgrid(np.arange(i_lo, i_hi + 1), np.arange(j_lo, j_hi + 1), indexing="ij")
                d = q - p
                L2 = float(d @ d)
                t = np.zeros(ii.shape) if L2 == 0 else np.clip(((ii - p[0]) * d[0] + (jj - p[1]) * d[1]) / L2, 0, 1)
                near = (ii - p[0] - t * d[0]) ** 2 + (jj - p[1] - t * d[1]) ** 2 <= h * h
                mask[i_lo:i_hi + 1, j_lo:j_hi + 1] |= near.astype(mask.dtype)
    return mask


def rasterize(elements, canvas: Canvas, layers, width: float) -> np.ndarray:
    """uint8 [X, Y]: the union of the elements of ``layers`` (polygons filled, lines ``width`` cells wide)."""
    mask = np.zeros(canvas.dims, np.uint8)
    chosen = [e for e in elements if e.layer in layers]
    draw_polygons(mask, canvas, [e for e in chosen if not e.is_line])
    draw_lines(mask, canvas, [e for e in chosen if e.is_line], width)
    return mask


def reference_mask(elements, canvas: Canvas, layers, width: float) -> np.ndarray:
    """The slow oracle of :func:`rasterize`: a polygon cell when shapely says its centre lies inside, a line cell when
    its centre lies within ``width / 2`` cells of the polyline."""
    import shapely
    from shapely.geometry import LineString, Polygon

    c = canvas.centres().reshape(-1, 2)
    out = np.zeros(len(c), bool)
    for e in elements:
        if e.layer not in layers:
            continue
        if e.is_line:
            for r in e.rings:
                out |= shapely.distance(LineString(r), shapely.points(c)) <= width / 2 * canvas.cell
        else:
            out |= shapely.contains_xy(Polygon(e.rings[0], [h for h in e.rings[1:] if len(h) >= 3]), c[:, 0], c[:, 1])
    return out.reshape(canvas.dims).astype(np.uint8)
