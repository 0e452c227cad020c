"""The map geometry of every key frame, read through the devkit's ``NuScenesMap`` (map expansion v1.3,
``DATAROOT/maps/expansion/<location>.json``, the location from the scene's ``log``).

For each key frame, the records of ``classes.STORED_LAYERS`` inside a square BEV patch of half-size
``MAP_PATCH_HALF_M`` around the reference pose are stored as vectors in the *reference frame*: the key frame's
CAM_FRONT ego pose made planar (its x, y and yaw; the map is 2-D), x forward, y left, the frame of the model's
volume (conventions.py). The public code uses other frames: BEVFusion's ``LoadBEVSegmentation`` takes the patch in
the LIDAR_TOP sensor's pose (x right, y forward on nuScenes' rig) and UniAD the LIDAR_TOP key frame's ego pose,
rotated to image axes; the geometry is the same, the frame differs by that rigid motion.

UniAD's ``contour`` is built as its ``VectorizedLocalMap`` builds it, on its own patch (``UNIAD_PATCH_M``): the
re-sampling that draws it starts where each ring starts, and that depends on the exact inputs of its union.
A patch is clipped as the devkit's ``get_map_geom`` clips it (shapely intersection with the patch; invalid polygons
of the non-drivable layers skipped, as the devkit does), but records are found with one shapely STRtree per layer
instead of the devkit's scan of every record per call, which is what makes trainval-sized maps affordable.
``MAP_PATCH_HALF_M`` covers UniAD's 102.4 m canvas under any BEV rotation (51.2 m x sqrt 2 = 72.4 m).
"""

from __future__ import annotations

import contextlib
import io
import logging
from pathlib import Path

import numpy as np

from visionpad.map.classes import DERIVED_LAYERS, LINE_LAYERS, POLYGON_LAYERS, UNIAD_PATCH_M
from visionpad.map.published import UNIAD_CONTOUR_INSET_M
from visionpad.safe_paths import check_name

from .errors import PrepError

logger = logging.getLogger(__name__)
MAP_PATCH_HALF_M = 75.0


def map_file(dataroot, location: str) -> Path:
    """DATAROOT/maps/expansion/<location>.json, the location a safe name (a space, as in Lyft's 'Palo Alto', is)."""
    return Path(dataroot) / "maps" / "expansion" / (check_name(location, "map location") + ".json")


def planar_pose(T_global_ego: np.ndarray) -> np.ndarray:
    """[4, 4] the pose's x, y and yaw (z, roll and pitch dropped): the frame map vectors are stored in."""
    T = np.asarray(T_global_ego, np.float64).reshape(4, 4)
    yaw = np.arctan2(T[1, 0], T[0, 0])
    P = np.eye(4)
    P[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    P[:2, 3] = T[:2, 3]
    return P


def _polygons(geom) -> list:
    if geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        return [geom]
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in _polygons(g)]
    return []


def _lines(geom) -> list:
    if geom.is_empty:
        return []
    if geom.geom_type in ("LineString", "LinearRing"):
        return [geom]
    if hasattr(geom, "geoms"):
        return [ln for g in geom.geoms for ln in _lines(g)]
    return []


class MapPatches:
    """One location's map, loaded with the devkit and indexed per layer; :meth:`elements` cuts one patch."""

    def __init__(self, dataroot, location: str):
        from nuscenes.map_expansion.map_api import NuScenesMap
        from shapely.strtree import STRtree

        path = map_file(dataroot, location)
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                self.map = NuScenesMap(str(dataroot), location)
        except Exception as e:  # the devkit asserts, raises KeyError/TypeError or a JSON error on a bad file
            raise PrepError(f"{path}: the devkit's NuScenesMap could not load it ({type(e).__name__}: {e})") from None
        self.location = location
        self.layers = {}   # layer -> (tokens, geometries, STRtree)
        skipped = 0
        for layer in POLYGON_LAYERS:
            toks, geoms = [], []
            for rec in getattr(self.map, layer):
                tokens = rec["polygon_tokens"] if layer == "drivable_area" else [rec["polygon_token"]]
                for pt in tokens:
                    poly = self.map.extract_polygon(pt)
                    if layer != "drivable_area" and not poly.is_valid:  # the devkit skips these too
                        skipped += 1
                        continue
                    toks.append(rec["token"])
                    geoms.append(poly)
            self.layers[layer] = (toks, geoms, STRtree(geoms))
        for layer in LINE_LAYERS:
            toks, geoms = [], []
            for rec in getattr(self.map, layer):
                ln = self.map.extract_line(rec["line_token"])
                if not ln.is_empty:
                    toks.append(rec["token"])
                    geoms.append(ln)
            self.layers[layer] = (toks, geoms, STRtree(geoms))
        if skipped:
            logger.info("%s: %d invalid polygon(s) skipped, as the devkit's get_map_geom does", path, skipped)

    def _query(self, layer, patch):
        """The records of ``layer`` whose bounds meet ``patch``, in the map file's order (the devkit's scan order:
        BEVFusion's masks clear a polygon's holes after the polygons before it, UniAD's union starts from it)."""
        toks, geoms, tree = self.layers[layer]
        return [(toks[i], geoms[i]) for i in sorted(tree.query(patch))]

    def uniad_contours(self, P: np.ndarray) -> list:
        """UniAD's contour vectors at the planar pose ``P`` [4, 4], in its frame: ``VectorizedLocalMap`` with its
        ``patch_size`` (``UNIAD_PATCH_M``), the same calls in the same order (the devkit's ``_get_layer_polygon`` of
        ``road_segment`` and ``lane``: each polygon clipped to the rotated patch, rotated and moved to the patch
        centre; ``poly_geoms_to_vectors``: the union, exteriors clockwise and holes counter-clockwise, the part
        inside the patch shrunk by 0.2 m, merged). Where a ring starts decides where UniAD's 1 m re-sampling starts,
        and the union's starting vertex depends on exactly these inputs, so they are reproduced rather than derived
        from the stored polygons."""
        from nuscenes.map_expansion.map_api import NuScenesMapExplorer
        from shapely import affinity, ops
        from shapely.geometry import LinearRing, MultiLineString, MultiPolygon, box

        x, y = float(P[0, 3]), float(P[1, 3])
        angle = float(np.arctan2(P[1, 0], P[0, 0])) / np.pi * 180
        half = UNIAD_PATCH_M / 2
        patch = NuScenesMapExplorer.get_patch_coord((x, y, UNIAD_PATCH_M, UNIAD_PATCH_M), angle)
        unions = []
        for layer in ("road_segment", "lane"):
            polys = []
            for _, g in self._query(layer, patch):
                p = g.intersection(patch)
                if not p.is_empty:
                    p = affinity.rotate(p, -angle, origin=(x, y), use_radians=False)
                    p = affinity.affine_transform(p, [1.0, 0.0, 0.0, 1.0, -x, -y])
                    polys.append(MultiPolygon([p]) if p.geom_type == "Polygon" else p)
            unions.append(ops.unary_union(polys))
        union = ops.unary_union(unions)
        if union.is_empty:
            return []
        union = union if union.geom_type == "MultiPolygon" else MultiPolygon([union])
        inner = box(-half + UNIAD_CONTOUR_INSET_M, -half + UNIAD_CONTOUR_INSET_M, half - UNIAD_CONTOUR_INSET_M,
                    half - UNIAD_CONTOUR_INSET_M)
        rings = [(p.exterior, False) for p in union.geoms] + [(h, True) for p in union.geoms for h in p.interiors]
        out = []
        for ring, ccw in rings:
            if ring.is_ccw != ccw:
                ring = LinearRing(list(ring.coords)[::-1])
            piece = ring.intersection(inner)
            if isinstance(piece, MultiLineString):
                piece = ops.linemerge(piece)
            out.extend(_lines(piece))
        return out

    def elements(self, T_global_ref: np.ndarray, half: float = MAP_PATCH_HALF_M) -> list[dict]:
        """The patch's records as ``{"layer", "token", "rings": [flat float32 x, y, ...]}`` in the planar reference
        frame of ``T_global_ref`` [4, 4] (polygons: exterior first, then holes; lines: one polyline each)."""
        from shapely import affinity
        from shapely.geometry import LineString, box

        P = planar_pose(T_global_ref)
        c, s = P[0, 0], P[1, 0]
        tx, ty = P[0, 3], P[1, 3]
        # global -> reference: R^T (p - t)
        to_ref = [c, s, -s, c, -(c * tx + s * ty), s * tx - c * ty]
        to_global = [c, -s, s, c, tx, ty]
        patch = affinity.affine_transform(box(-half, -half, half, half), to_global)
        out = []

        def ring(coords):
            return np.asarray(coords, np.float32)[:, :2].reshape(-1).tolist()

        def add_polygon(layer, tok, poly):
            p = affinity.affine_transform(poly, to_ref)
            out.append({"layer": layer, "token": tok,
                        "rings": [ring(p.exterior.coords)] + [ring(h.coords) for h in p.interiors]})

        def add_line(layer, tok, ln):
            out.append({"layer": layer, "token": tok, "rings": [ring(affinity.affine_transform(ln, to_ref).coords)]})

        for layer in POLYGON_LAYERS:
            for tok, g in self._query(layer, patch):
                for p in _polygons(g.intersection(patch)):
                    add_polygon(layer, tok, p)
        for layer in LINE_LAYERS:
            for tok, g in self._query(layer, patch):
                for ln in _lines(g.intersection(patch)):
                    add_line(layer, tok, ln)
        for ln in self.uniad_contours(P):   # already in the reference frame
            out.append({"layer": "contour", "token": "", "rings": [ring(ln.coords)]})
        # UniAD's ped crossing lines: the two longest edges of each polygon's exterior, clipped to the patch
        for tok, g in self._query("ped_crossing", patch):
            xy = np.asarray(g.exterior.coords)
            d = np.square(xy[1:] - xy[:-1]).sum(1)
            for i in np.argsort(d, kind="stable")[-2:]:
                for ln in _lines(LineString(xy[i:i + 2]).intersection(patch)):
                    add_line("ped_crossing_edge", tok, ln)
        assert set(e["layer"] for e in out) <= set(POLYGON_LAYERS + LINE_LAYERS + DERIVED_LAYERS)
        return out


_CACHE: dict = {}


def patches_for(dataroot, location: str, sha256: str) -> MapPatches:
    """This process's MapPatches of a map file (loaded once per worker process and file version)."""
    key = (str(dataroot), location, sha256)
    if key not in _CACHE:  # nuScenes has four locations: all stay loaded (a shard's scenes alternate between them)
        _CACHE[key] = MapPatches(dataroot, location)
    return _CACHE[key]
