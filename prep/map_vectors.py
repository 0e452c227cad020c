"""The map geometry of every key frame, read through the devkit's ``NuScenesMap`` (map expansion v1.3,
``DATAROOT/maps/expansion/<location>.json``, the location from the scene's ``log``).

For each key frame, the records of ``classes.STORED_LAYERS`` inside a square BEV patch of half-size
``MAP_PATCH_HALF_M`` around the reference pose are stored as vectors in the *reference frame*: the key frame's
CAM_FRONT ego pose made planar (its x, y and yaw; the map is 2-D), x forward, y left, the frame of the model's
volume (conventions.py). The public code uses other frames: BEVFusion's ``LoadBEVSegmentation`` takes the patch in
the LIDAR_TOP sensor's pose (x right, y forward on nuScenes' rig) and UniAD the LIDAR_TOP key frame's ego pose,
rotated to image axes; the geometry is the same, the frame differs by that rigid motion.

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

from visionpad.map.classes import DERIVED_LAYERS, LINE_LAYERS, POLYGON_LAYERS
from visionpad.safe_paths import check_name

from .errors import PrepError

logger = logging.getLogger(__name__)
MAP_PATCH_HALF_M = 75.0
CONTOUR_MARGIN_M = 1.0   # road polygons are clipped this much beyond the patch before their union (speed only)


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
        toks, geoms, tree = self.layers[layer]
        return [(toks[i], geoms[i]) for i in tree.query(patch)]

    def elements(self, T_global_ref: np.ndarray, half: float = MAP_PATCH_HALF_M) -> list[dict]:
        """The patch's records as ``{"layer", "token", "rings": [flat float32 x, y, ...]}`` in the planar reference
        frame of ``T_global_ref`` [4, 4] (polygons: exterior first, then holes; lines: one polyline each)."""
        from shapely import affinity, ops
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
        # UniAD's contour: the boundary of the union of road segments and lanes, the part inside the patch
        wide = patch.buffer(CONTOUR_MARGIN_M, join_style="mitre")
        roads = [g.intersection(wide) for layer in ("road_segment", "lane") for _, g in self._query(layer, wide)]
        if roads:
            for ln in _lines(ops.unary_union(roads).boundary.intersection(patch)):
                add_line("contour", "", ln)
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
