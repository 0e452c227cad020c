"""The public protocols' map masks, drawn from the stored vectors: BEVFusion's and UniAD's own rasterisation.

BEVFusion (mit-han-lab/bevfusion ``LoadBEVSegmentation``) and UniAD's drivable area (its ``obtain_map_info``) call
the devkit's ``NuScenesMap.get_map_mask`` and transpose it to ``[C, x, y]``; UniAD's thing classes come from its
``VectorizedLocalMap`` and ``preprocess_map``. Both rules are reproduced here on a :class:`~visionpad.map.canvas.Canvas`
in the frame the vectors are given in (the dataset's reference frame: the documented equivalent of the peers'
patch, which BEVFusion takes at the LIDAR_TOP sensor pose and UniAD at the LIDAR_TOP key frame's ego pose):

* **the devkit's drawing** (:func:`devkit_polygons`, :func:`devkit_lines`): every element clipped to the canvas box,
  scaled to pixels with the devkit's pixel convention (cell i of the canvas is the pixel whose centre is the
  integer coordinate i, i.e. at ``x_min + i * cell``: half a cell below the centre the map head samples at, as in
  BEVFusion, whose ``BEVGridTransform`` samples at ``x_min + (i + 0.5) * cell``); polygons: vertices rounded (numpy's
  round, half to even), exterior filled with OpenCV ``fillPoly`` (every pixel an edge touches), then its holes
  cleared the same way; lines: vertices truncated to int32 and drawn with ``polylines`` at thickness 2;
* **UniAD's drawing** (:func:`uniad_polylines`, :func:`draw_uniad`): each line clipped to the canvas box, re-sampled every
  ``UNIAD_SAMPLE_DIST_M`` metres from its start (the last partial metre dropped, as its ``sample_pts_from_line``
  does), clipped again, vertices truncated and drawn at thickness 2. Its contours are stored by prep as UniAD
  builds them on its own patch (``prep.map_vectors.MapPatches.uniad_contours``: where a ring starts decides where
  the re-sampling starts, and that depends on the exact inputs of its union), and kept inside the canvas shrunk by
  ``UNIAD_CONTOUR_INSET_M``; on UniAD's canvas that is exactly its vectors.

OpenCV does the scan conversion (it is what the peers call, so the same call gives the same pixels); shapely does
the clipping and the re-sampling (the devkit's and UniAD's own library). A vertex that lands exactly on a half pixel
(polygons) or a whole pixel (lines) is decided by floating-point round-off in any implementation, the peers' own
included (their result depends on how the pose was represented); the equality tests use poses without such ties.
"""

from __future__ import annotations

import cv2
import numpy as np

from visionpad.map.canvas import Canvas

DEVKIT_LINE_THICKNESS = 2      # the devkit's mask_for_lines: cv2.polylines(..., 1, 2)
UNIAD_LINE_THICKNESS = 2       # UniAD's dataset: thickness 2 on its 200-pixel canvas
UNIAD_FILTER_EXTRA = 4         # its overlap filter draws each class thickness + 4 wide
UNIAD_SAMPLE_DIST_M = 1.0      # VectorizedLocalMap(sample_dist=1): a point every metre along each line
UNIAD_CONTOUR_INSET_M = 0.2    # poly_geoms_to_vectors keeps the road boundary inside the patch shrunk by 0.2 m


def _box(canvas: Canvas, inset: float = 0.0):
    from shapely.geometry import box

    return box(canvas.x_min + inset, canvas.y_min + inset, canvas.x_max - inset, canvas.y_max - inset)


def _to_pixels(xy: np.ndarray, canvas: Canvas) -> np.ndarray:  # [P, 2] metres -> [P, 2] (column x, row y) pixels
    """The devkit's ``affine_transform`` to the patch corner then ``scale`` by canvas / patch size."""
    X, Y = canvas.dims
    sx, sy = X / (canvas.x_max - canvas.x_min), Y / (canvas.y_max - canvas.y_min)
    return np.stack([(xy[:, 0] - canvas.x_min) * sx, (xy[:, 1] - canvas.y_min) * sy], 1)


def _parts(geom, kinds) -> list:
    """The pieces of ``geom`` of the shapely types ``kinds``, in order (what shapely 1.x iteration gave the peers)."""
    if geom.is_empty:
        return []
    if geom.geom_type in kinds:
        return [geom]
    return [p for g in getattr(geom, "geoms", ()) for p in _parts(g, kinds)]


def devkit_polygons(elements, canvas: Canvas) -> np.ndarray:
    """uint8 [X, Y]: the polygon ``elements`` (rings: exterior then holes) drawn as ``get_map_mask`` draws a layer,
    transposed to ``[x, y]`` as BEVFusion does."""
    from shapely.geometry import Polygon

    X, Y = canvas.dims
    img = np.zeros((Y, X), np.uint8)                # rows y, columns x: the devkit's canvas
    patch = _box(canvas)
    for e in elements:
        ext = np.asarray(e.rings[0], np.float64)
        if len(ext) < 3:
            continue
        poly = Polygon(ext, [np.asarray(h, np.float64) for h in e.rings[1:] if len(h) >= 3])
        clipped = _parts(poly.intersection(patch), ("Polygon",))
        if not clipped:
            continue
        # one polygon's parts: exteriors filled, then their holes cleared (mask_for_polygons)
        ext_px = [np.round(_to_pixels(np.asarray(p.exterior.coords), canvas)).astype(np.int32) for p in clipped]
        holes_px = [np.round(_to_pixels(np.asarray(h.coords), canvas)).astype(np.int32)
                    for p in clipped for h in p.interiors]
        cv2.fillPoly(img, ext_px, 1)
        if holes_px:
            cv2.fillPoly(img, holes_px, 0)
    return np.ascontiguousarray(img.T)


def _draw_polyline(img: np.ndarray, xy: np.ndarray, canvas: Canvas, thickness: int, min_points: int) -> None:
    px = _to_pixels(np.asarray(xy, np.float64).reshape(-1, 2), canvas).astype(np.int32)   # truncation, as int32 casts
    if len(px) >= min_points:
        cv2.polylines(img, [px.reshape(-1, 1, 2)], False, 1, thickness)


def devkit_lines(elements, canvas: Canvas, thickness: int = DEVKIT_LINE_THICKNESS) -> np.ndarray:
    """uint8 [X, Y]: the line ``elements`` drawn as ``get_map_mask`` draws a line layer (clipped, truncated to
    int32, ``polylines`` at ``thickness``), transposed to ``[x, y]``."""
    from shapely.geometry import LineString

    X, Y = canvas.dims
    img = np.zeros((Y, X), np.uint8)
    patch = _box(canvas)
    for e in elements:
        for ring in e.rings:
            r = np.asarray(ring, np.float64)
            if len(r) < 2:
                continue
            for part in _parts(LineString(r).intersection(patch), ("LineString", "Point")):
                _draw_polyline(img, np.asarray(part.coords), canvas, thickness, 1)
    return np.ascontiguousarray(img.T)


def uniad_sample(line, dist: float = UNIAD_SAMPLE_DIST_M) -> np.ndarray:
    """[P, 2]: the points every ``dist`` metres along ``line`` from its start, the end not added
    (``sample_pts_from_line`` with ``fixed_num=-1``)."""
    import shapely

    d = np.arange(0, line.length, dist)
    return shapely.get_coordinates(shapely.line_interpolate_point(line, d)).reshape(-1, 2)


def uniad_polylines(lines, canvas: Canvas) -> list:
    """UniAD's vectors ``lines`` (shapely lines clipped to the patch) as it draws them: each re-sampled every metre
    (vectors of fewer than 2 points dropped, as ``preprocess_map`` does) and clipped to the canvas again; [P, 2]
    metres per piece."""
    from shapely.geometry import LineString

    patch, out = _box(canvas), []
    for ln in lines:
        pts = uniad_sample(ln)
        if len(pts) >= 2:
            out.extend(np.asarray(p.coords) for p in _parts(LineString(pts).intersection(patch), ("LineString",)))
    return out


def draw_uniad(polylines, canvas: Canvas, thickness: int = UNIAD_LINE_THICKNESS) -> np.ndarray:
    """uint8 [X, Y]: :func:`uniad_polylines` drawn as ``line_geom_to_mask`` draws one class (truncated to int32,
    ``polylines`` at ``thickness``), transposed to ``[x, y]``."""
    X, Y = canvas.dims
    img = np.zeros((Y, X), np.uint8)
    for xy in polylines:
        _draw_polyline(img, xy, canvas, thickness, 2)
    return np.ascontiguousarray(img.T)


def uniad_clipped_lines(elements, canvas: Canvas, inset: float = 0.0) -> list:
    """The stored line ``elements`` as UniAD's vectors: each polyline clipped to the canvas box (shrunk by
    ``inset`` metres), one LineString per piece (its ``_get_layer_line`` / ``get_ped_crossing_line`` clip to the
    patch; its contours are kept inside the patch shrunk by ``UNIAD_CONTOUR_INSET_M``)."""
    from shapely.geometry import LineString

    patch, out = _box(canvas, inset), []
    for e in elements:
        for ring in e.rings:
            r = np.asarray(ring, np.float64)
            if len(r) >= 2:
                out.extend(_parts(LineString(r).intersection(patch), ("LineString",)))
    return out
