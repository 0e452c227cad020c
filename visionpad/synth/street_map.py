"""The street map of a synthetic scene: one layout that the images paint, the Occ3D labels classify and the map
expansion JSON (``maps/expansion/<location>.json``, v1.3, read by the devkit's ``NuScenesMap``) describes.

Road coordinates: ``s`` is the arc length along the ego's path (a circle of radius speed / yaw rate, or a line)
and ``lat`` the signed distance to its left. Every map element is a rectangle in road coordinates (along the
path: a band between two parallel curves; across it: a radial band) or a line of constant ``lat`` or constant
``s``, so membership is exact arithmetic (:meth:`StreetLayout.layer_mask`) and the JSON polygons are the same
rectangles with their curved edges sampled every ``EDGE_STEP_M`` (chord error <= EDGE_STEP_M^2 / (8 r) <= 1.7 mm
at the tightest radius, 300 m).

The street (``lat`` in metres): three lanes of 3.5 m centred at -3.5 (the ego's direction), 0 (the ego's lane) and
+3.5 (oncoming); a dashed white lane divider at -1.75, a solid yellow road divider at +1.75 between the
directions; parking strips to +-7 (parked cars stand there); sidewalks (walkway) 7-10; terrain beyond. A side
street (``cross_s``) crosses at right angles: a 7 m roadway with two lanes and a yellow centre line, 3.5 m
sidewalks either side (the band that the world keeps free of buildings), zebra crossings across the side street's
mouths and across the main street either side of the intersection, stop lines before the crossings for the
approaching lanes, and an intersection road segment. The map reaches ``MAP_BEHIND_M`` behind the first ego position
and ``MAP_AHEAD_M`` beyond the last, so every key frame's BEV patch of +-75 m lies on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ROAD_HALF_WIDTH_M = 7.0      # lanes at +-3.5 m and parked cars at +-6 m stand on the road (drivable area)
SIDEWALK_OUTER_M = 10.0      # barriers, cones, pedestrians and cycles stand on the sidewalk (7-10 m)
LANE_WIDTH_M = 3.5
LANE_CENTRES_M = (-3.5, 0.0, 3.5)         # the ego's direction (right), the ego's lane, oncoming (left)
LANE_DIVIDER_LAT_M = -1.75                 # between the two lanes of the ego's direction (dashed white)
ROAD_DIVIDER_LAT_M = 1.75                  # between the directions (solid yellow)
CROSS_HALF_WIDTH_M = 7.0     # half width of the side street (roadway + sidewalks), kept free of buildings
CROSS_ROAD_HALF_M = 3.5      # half width of the side street's roadway
CROSS_LANE_OFFSET_M = 1.75   # lanes of the side street, either side of its centre line
SIDE_STREET_LEN_M = 80.0     # the side street reaches this far either side of the main street
MAP_BEHIND_M = 120.0
MAP_AHEAD_M = 150.0
CROSSING_NEAR_M, CROSSING_FAR_M = 4.5, 7.5  # main-street zebra: this far before/after the side street's centre
STOP_LINE_NEAR_M, STOP_LINE_FAR_M = 8.5, 9.0  # main-street stop lines, before the zebra
SIDE_STOP_NEAR_M, SIDE_STOP_FAR_M = 10.5, 11.0  # side-street stop lines (from the main street's centre)
ZEBRA_BAR_M = 0.5            # zebra bars and gaps
LANE_PAINT_M = 0.2           # width of the dashed lane divider's paint
ROAD_PAINT_M = 0.25          # width of the yellow road divider's paint
DASH_M = 3.0                 # dash and gap of the lane divider
EDGE_STEP_M = 2.0            # vertex spacing of the map's curved edges

# surface codes of the ground (``surface``)
TERRAIN, SIDEWALK, ASPHALT, PAINT_WHITE, PAINT_YELLOW = range(5)


@dataclass(frozen=True)
class RoadFrame:
    """The ego's path: start point [2], start heading, signed radius (> 0 turns left; inf = straight)."""

    start_xy: tuple
    start_yaw: float
    radius: float

    @classmethod
    def of_path(cls, start_xy, start_yaw: float, speed: float, yaw_rate: float) -> "RoadFrame":
        r = np.inf if abs(yaw_rate) < 1e-9 or speed <= 0 else speed / yaw_rate
        return cls((float(start_xy[0]), float(start_xy[1])), float(start_yaw), float(r))

    @property
    def straight(self) -> bool:
        return not np.isfinite(self.radius)

    def _basis(self):
        t0 = np.array([np.cos(self.start_yaw), np.sin(self.start_yaw)])
        return np.asarray(self.start_xy, float), t0, np.array([-t0[1], t0[0]])

    def to_global(self, s, lat) -> np.ndarray:  # [...] road coordinates -> [..., 2] global xy
        s, lat = np.broadcast_arrays(np.asarray(s, float), np.asarray(lat, float))
        p0, t0, n0 = self._basis()
        if self.straight:
            return p0 + s[..., None] * t0 + lat[..., None] * n0
        r = self.radius
        phi = self.start_yaw + s / r
        rad = (r - lat)[..., None]
        return p0 + r * n0 + rad * np.stack([np.sin(phi), -np.cos(phi)], -1)

    def to_road(self, xy) -> tuple[np.ndarray, np.ndarray]:  # [..., 2] global -> (s [...], lat [...])
        xy = np.asarray(xy, float)
        p0, t0, n0 = self._basis()
        if self.straight:
            d = xy - p0
            return d @ t0, d @ n0
        r = self.radius
        d = xy - (p0 + r * n0)
        sg = np.sign(r)
        lat = r - sg * np.linalg.norm(d, axis=-1)
        phi = np.arctan2(sg * d[..., 0], -sg * d[..., 1])
        dphi = np.mod(phi - self.start_yaw + np.pi, 2 * np.pi) - np.pi
        return r * dphi, lat

    def heading(self, s) -> np.ndarray:
        return self.start_yaw + (0.0 if self.straight else np.asarray(s, float) / self.radius)

    def metric_along(self, ds, lat) -> np.ndarray:
        """Metres covered by an arc-length step ``ds`` at lateral offset ``lat`` (radial bands narrow outwards)."""
        return np.abs(ds) if self.straight else np.abs(ds) * np.abs(self.radius - np.asarray(lat)) / abs(self.radius)


@dataclass(frozen=True)
class Rect:
    """A map polygon: ``s0 <= s <= s1`` and ``l0 <= lat <= l1``; ``meta`` holds the layer record's extra fields."""

    layer: str
    key: str
    s0: float
    s1: float
    l0: float
    l1: float
    meta: dict = field(default_factory=dict, hash=False, compare=False)

    def contains(self, s, lat) -> np.ndarray:
        return (s >= self.s0) & (s <= self.s1) & (lat >= self.l0) & (lat <= self.l1)


@dataclass(frozen=True)
class Line:
    """A map line from (s0, l0) to (s1, l1) with s or lat constant."""

    layer: str
    key: str
    s0: float
    l0: float
    s1: float
    l1: float

    def road_points(self) -> np.ndarray:  # [P, 2] (s, lat), sampled along s every EDGE_STEP_M
        n = max(1, int(np.ceil(abs(self.s1 - self.s0) / EDGE_STEP_M)))
        t = np.linspace(0.0, 1.0, n + 1)
        return np.stack([self.s0 + t * (self.s1 - self.s0), self.l0 + t * (self.l1 - self.l0)], 1)


def _arc(s0, s1):
    n = max(1, int(np.ceil(abs(s1 - s0) / EDGE_STEP_M)))
    return np.linspace(s0, s1, n + 1)


def rect_outline(frame: RoadFrame, r: Rect) -> np.ndarray:
    """[P, 2] global ring (counter-clockwise in road coordinates, not closed): the two curved edges sampled."""
    a = _arc(r.s0, r.s1)
    s = np.concatenate([a, a[::-1]])
    lat = np.concatenate([np.full(len(a), r.l0), np.full(len(a), r.l1)])
    return frame.to_global(s, lat)


@dataclass
class StreetLayout:
    """Every map element of one scene (``elements``), built by :func:`street_layout`."""

    frame: RoadFrame
    s_min: float
    s_max: float
    cross_s: float | None
    rects: list = field(default_factory=list)
    lines: list = field(default_factory=list)

    def layer_rects(self, layer: str) -> list:
        return [r for r in self.rects if r.layer == layer]

    def layer_mask(self, layer: str, xy) -> np.ndarray:
        """bool [...]: the global points ``xy`` [..., 2] inside a polygon of ``layer`` (exact, in road coordinates)."""
        s, lat = self.frame.to_road(xy)
        out = np.zeros(s.shape, bool)
        for r in self.layer_rects(layer):
            out |= r.contains(s, lat)
        return out

    def ground_class(self, xy) -> np.ndarray:
        """uint8 [...] surface class: ASPHALT (drivable area), SIDEWALK (walkway) or TERRAIN (elsewhere)."""
        s, lat = self.frame.to_road(xy)
        out = np.full(s.shape, TERRAIN, np.uint8)
        for layer, code in (("walkway", SIDEWALK), ("drivable_area", ASPHALT)):
            for r in self.layer_rects(layer):
                out[r.contains(s, lat)] = code
        return out

    def surface(self, xy) -> np.ndarray:
        """uint8 [...]: the ground class with the paint on it (zebra bars, stop lines, dividers)."""
        s, lat = self.frame.to_road(xy)
        out = self.ground_class(xy)
        white = np.zeros(s.shape, bool)
        for r in self.layer_rects("ped_crossing"):
            inside = r.contains(s, lat)
            if r.meta["bars_along"] == "s":   # across the main street: bars parallel to its traffic
                bar = np.floor((lat - r.l0) / ZEBRA_BAR_M) % 2 == 0
            else:                              # across the side street: bars along its traffic (lat)
                bar = np.floor(self.frame.metric_along(s - r.s0, lat) / ZEBRA_BAR_M) % 2 == 0
            white |= inside & bar
        for r in self.layer_rects("stop_line"):
            white |= r.contains(s, lat)
        yellow = np.zeros(s.shape, bool)
        for ln in self.lines:
            if ln.l0 == ln.l1:   # along the main street
                near = np.abs(lat - ln.l0)
                within = (s >= min(ln.s0, ln.s1)) & (s <= max(ln.s0, ln.s1))
            else:                # along the side street
                near = self.frame.metric_along(s - ln.s0, lat)
                within = (lat >= min(ln.l0, ln.l1)) & (lat <= max(ln.l0, ln.l1))
            if ln.layer == "lane_divider":
                white |= within & (near <= LANE_PAINT_M / 2) & (np.mod(s - ln.s0, 2 * DASH_M) < DASH_M)
            else:
                yellow |= within & (near <= ROAD_PAINT_M / 2)
        out[white] = PAINT_WHITE
        out[yellow] = PAINT_YELLOW
        return out


def street_layout(frame: RoadFrame, s_min: float, s_max: float, cross_s: float | None) -> StreetLayout:
    """The elements of one scene's map (see the module docstring for the street's design)."""
    L = StreetLayout(frame, s_min, s_max, cross_s)
    R, W = ROAD_HALF_WIDTH_M, SIDEWALK_OUTER_M
    edges = (-5.25, -1.75, 1.75, 5.25)
    lanes = [(edges[i], edges[i + 1], +1 if LANE_CENTRES_M[i] <= 0 else -1) for i in range(3)]  # (l0, l1, direction)
    if cross_s is None:
        pieces, div_pieces = [(s_min, s_max)], [(s_min, s_max)]
    else:
        c, h = cross_s, CROSS_ROAD_HALF_M
        pieces = [(s_min, c - h), (c + h, s_max)]
        div_pieces = [(s_min, c - STOP_LINE_FAR_M), (c + STOP_LINE_FAR_M, s_max)]
    L.rects.append(Rect("drivable_area", "main", s_min, s_max, -R, R))
    for i, (a, b) in enumerate(pieces):
        L.rects.append(Rect("road_segment", f"main{i}", a, b, -R, R, {"is_intersection": False}))
        for j, (l0, l1, d) in enumerate(lanes):
            L.rects.append(Rect("lane", f"main{i}_lane{j}", a, b, l0, l1, {"direction": d, "along": "s"}))
        for side in (-1, 1):
            L.rects.append(Rect("walkway", f"main{i}_walk{side:+d}", a, b, *sorted((side * R, side * W))))
    for i, (a, b) in enumerate(div_pieces):
        L.lines.append(Line("lane_divider", f"main{i}", a, LANE_DIVIDER_LAT_M, b, LANE_DIVIDER_LAT_M))
        L.lines.append(Line("road_divider", f"main{i}", a, ROAD_DIVIDER_LAT_M, b, ROAD_DIVIDER_LAT_M))
    if cross_s is not None:
        c, h, hw, far = cross_s, CROSS_ROAD_HALF_M, CROSS_HALF_WIDTH_M, SIDE_STREET_LEN_M
        L.rects.append(Rect("road_segment", "intersection", c - h, c + h, -R, R, {"is_intersection": True}))
        for side in (-1, 1):
            arm = sorted((side * R, side * far))
            tag = f"arm{side:+d}"
            L.rects.append(Rect("drivable_area", tag, c - h, c + h, *arm))
            L.rects.append(Rect("road_segment", tag, c - h, c + h, *arm, {"is_intersection": False}))
            # the side street's lanes: s < c drives towards -lat, s > c towards +lat (as the crossing traffic)
            L.rects.append(Rect("lane", f"{tag}_lane-", c - h, c, *arm, {"direction": -1, "along": "lat"}))
            L.rects.append(Rect("lane", f"{tag}_lane+", c, c + h, *arm, {"direction": +1, "along": "lat"}))
            L.rects.append(Rect("walkway", f"{tag}_walk-", c - hw, c - h, *sorted((side * W, side * far))))
            L.rects.append(Rect("walkway", f"{tag}_walk+", c + h, c + hw, *sorted((side * W, side * far))))
            L.rects.append(Rect("ped_crossing", tag, c - h, c + h, *sorted((side * R, side * W)),
                                {"bars_along": "lat", "road_segment": tag}))
            # stop line of the lane approaching the main street, before the zebra
            stop = sorted((side * SIDE_STOP_NEAR_M, side * SIDE_STOP_FAR_M))
            L.rects.append(Rect("stop_line", tag, *((c - h, c) if side > 0 else (c, c + h)), *stop,
                                {"cue": f"ped_crossing:{tag}"}))
            L.lines.append(Line("road_divider", tag, c, side * SIDE_STOP_FAR_M, c, side * far))
        for name, (a, b), stop, lane_span in (
                ("before", (c - CROSSING_FAR_M, c - CROSSING_NEAR_M), (c - STOP_LINE_FAR_M, c - STOP_LINE_NEAR_M),
                 (edges[0], edges[2])),
                ("after", (c + CROSSING_NEAR_M, c + CROSSING_FAR_M), (c + STOP_LINE_NEAR_M, c + STOP_LINE_FAR_M),
                 (edges[2], edges[3]))):
            L.rects.append(Rect("ped_crossing", name, a, b, -R, R, {"bars_along": "s", "road_segment": "main0"
                                                                     if name == "before" else "main1"}))
            L.rects.append(Rect("stop_line", name, *stop, *lane_span, {"cue": f"ped_crossing:{name}"}))
    return L


# -------------------------------------------------------------------------------- map expansion JSON
MAP_VERSION = "1.3"
POLYGON_LAYERS = ("drivable_area", "road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line",
                  "carpark_area")
LINE_LAYERS = ("road_divider", "lane_divider", "traffic_light")
ALL_LAYERS = ("polygon", "line", "node") + POLYGON_LAYERS + LINE_LAYERS + ("lane_connector",)


def empty_map() -> dict:
    """A map expansion JSON with every key the devkit reads, all empty."""
    return {"version": MAP_VERSION, "canvas_edge": [0.0, 0.0], **{k: [] for k in ALL_LAYERS},
            "arcline_path_3": {}, "connectivity": {}}


def merge_map(js: dict, part: dict) -> dict:
    """Add the records of map ``part`` (one scene's) to ``js``; ``canvas_edge`` is set later by :func:`finish_map`."""
    for k in ALL_LAYERS:
        js[k].extend(part[k])
    for k in ("arcline_path_3", "connectivity"):
        js[k].update(part[k])
    return js


def finish_map(js: dict, margin: float) -> dict:
    """Set ``canvas_edge`` (the devkit's map extent, metres) to cover every node plus ``margin``."""
    xy = np.array([[n["x"], n["y"]] for n in js["node"]]).reshape(-1, 2)
    js["canvas_edge"] = [float(np.ceil(xy[:, 0].max(initial=0.0) + margin)),
                         float(np.ceil(xy[:, 1].max(initial=0.0) + margin))]
    return js


def add_scene(js: dict, layout: StreetLayout, tok) -> None:
    """Append one scene's records to the map ``js``; ``tok(*parts)`` makes a deterministic token."""
    nodes = js["node"]

    def node_tokens(xy, *key):
        toks = []
        for i, (x, y) in enumerate(np.asarray(xy, float)):
            t = tok("node", *key, i)
            nodes.append({"token": t, "x": float(x), "y": float(y)})
            toks.append(t)
        return toks

    def polygon(r: Rect):
        t = tok("polygon", r.layer, r.key)
        js["polygon"].append({"token": t, "exterior_node_tokens": node_tokens(rect_outline(layout.frame, r), r.layer,
                                                                             r.key), "holes": []})
        return t

    def line(key, xy):
        t = tok("line", *key)
        js["line"].append({"token": t, "node_tokens": node_tokens(xy, "line", *key)})
        return t

    frame = layout.frame
    rec = lambda layer, key: tok(layer, key)
    drivable = rec("drivable_area", "scene")
    js["drivable_area"].append({"token": drivable, "polygon_tokens": [polygon(r) for r in layout.layer_rects(
        "drivable_area")]})
    for r in layout.layer_rects("road_segment"):
        js["road_segment"].append({"token": rec("road_segment", r.key), "polygon_token": polygon(r),
                                   "is_intersection": bool(r.meta["is_intersection"]), "drivable_area_token": drivable})
    divider_nodes = {}
    for ln in layout.lines:
        t = line((ln.layer, ln.key), frame.to_global(*ln.road_points().T))
        nodes_of_line = js["line"][-1]["node_tokens"]
        if ln.layer == "lane_divider":
            divider_nodes[ln.key] = nodes_of_line
            js["lane_divider"].append({"token": rec("lane_divider", ln.key), "line_token": t, "lane_divider_segments": [
                {"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in nodes_of_line]})
        else:
            seg = "main0" if ln.key.startswith("main") else ln.key
            js["road_divider"].append({"token": rec("road_divider", ln.key), "line_token": t,
                                       "road_segment_token": rec("road_segment", seg)})
    for r in layout.layer_rects("lane"):
        d, along = r.meta["direction"], r.meta["along"]
        if along == "s":
            s_from, s_to = (r.s0, r.s1) if d > 0 else (r.s1, r.s0)
            ends = [frame.to_global([s_from, s_from], [r.l0, r.l1]), frame.to_global([s_to, s_to], [r.l0, r.l1])]
        else:
            l_from, l_to = (r.l0, r.l1) if d > 0 else (r.l1, r.l0)
            ends = [frame.to_global([r.s0, r.s1], [l_from, l_from]), frame.to_global([r.s0, r.s1], [l_to, l_to])]
        t = rec("lane", r.key)
        # the dashed divider bounds the two lanes of the ego's direction: left of the outer one, right of the ego's
        piece = r.key.split("_")[0]
        left = right = []
        if along == "s" and piece in divider_nodes:
            if r.l1 == LANE_DIVIDER_LAT_M:
                left = divider_nodes[piece]
            elif r.l0 == LANE_DIVIDER_LAT_M:
                right = divider_nodes[piece]
        js["lane"].append({"token": t, "polygon_token": polygon(r), "lane_type": "CAR",
                           "from_edge_line_token": line(("lane_from", r.key), ends[0]),
                           "to_edge_line_token": line(("lane_to", r.key), ends[1]),
                           "left_lane_divider_segments": [{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"}
                                                          for n in left],
                           "right_lane_divider_segments": [{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"}
                                                           for n in right]})
        js["arcline_path_3"][t] = [_centre_arcline(frame, r, d, along)]
        js["connectivity"][t] = {"incoming": [], "outgoing": []}
    for r in layout.layer_rects("walkway"):
        js["walkway"].append({"token": rec("walkway", r.key), "polygon_token": polygon(r)})
    for r in layout.layer_rects("ped_crossing"):
        js["ped_crossing"].append({"token": rec("ped_crossing", r.key), "polygon_token": polygon(r),
                                   "road_segment_token": rec("road_segment", r.meta["road_segment"])})
    for r in layout.layer_rects("stop_line"):
        cue = r.meta["cue"].split(":")[1]
        js["stop_line"].append({"token": rec("stop_line", r.key), "polygon_token": polygon(r),
                                "stop_line_type": "PED_CROSSING", "ped_crossing_tokens": [rec("ped_crossing", cue)],
                                "traffic_light_tokens": [], "road_block_token": ""})


def _centre_arcline(frame: RoadFrame, r: Rect, direction: int, along: str) -> dict:
    """The lane's centre line as one nuScenes arcline path (a circular arc, or a straight segment)."""
    if along == "s":
        lc = (r.l0 + r.l1) / 2
        s_from, s_to = (r.s0, r.s1) if direction > 0 else (r.s1, r.s0)
        x, y = frame.to_global(s_from, lc)
        yaw = float(frame.heading(s_from)) + (0.0 if direction > 0 else np.pi)
        if frame.straight:
            return {"start_pose": [float(x), float(y), yaw], "end_pose": [], "shape": "LSL", "radius": 999.0,
                    "segment_length": [0.0, float(abs(r.s1 - r.s0)), 0.0]}
        R = frame.radius - lc                      # signed radius of the lane's centre
        left = (R > 0) == (direction > 0)          # turning left when travelling this way
        return {"start_pose": [float(x), float(y), yaw], "end_pose": [], "shape": "LSL" if left else "RSR",
                "radius": float(abs(R)), "segment_length": [float(abs(r.s1 - r.s0) * abs(R) / abs(frame.radius)),
                                                            0.0, 0.0]}
    sc = (r.s0 + r.s1) / 2
    l_from, l_to = (r.l0, r.l1) if direction > 0 else (r.l1, r.l0)
    x, y = frame.to_global(sc, l_from)
    yaw = float(frame.heading(sc)) + (np.pi / 2 if direction > 0 else -np.pi / 2)
    return {"start_pose": [float(x), float(y), yaw], "end_pose": [], "shape": "LSL", "radius": 999.0,
            "segment_length": [0.0, float(abs(l_to - l_from)), 0.0]}
