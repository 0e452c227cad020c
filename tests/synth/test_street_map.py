"""The synthetic street map: road coordinates follow the ego's path, the map expansion JSON loads in the devkit's
NuScenesMap and its masks are the world's analytic ones, scenes of one map never overlap, and the ground that the
images and the Occ3D labels show is the map's."""

import contextlib
import io
import json

import numpy as np
import pytest

from visionpad.synth import street_map as sm
from visionpad.synth import raycast, world

LOCATION = "boston-seaport"


def _map_root(tmp_path, layouts):
    js = sm.empty_map()
    for i, lay in enumerate(layouts):
        sm.add_scene(js, lay, lambda *p, i=i: "-".join(map(str, (i,) + p)))
    sm.finish_map(js, 100.0)
    (tmp_path / "maps" / "expansion").mkdir(parents=True)
    (tmp_path / "maps" / "expansion" / f"{LOCATION}.json").write_text(json.dumps(js))
    from nuscenes.map_expansion.map_api import NuScenesMap

    with contextlib.redirect_stdout(io.StringIO()):
        return NuScenesMap(str(tmp_path), LOCATION), js


CURVED = sm.street_layout(sm.RoadFrame((900.0, 700.0), 0.7, -320.0), -120.0, 200.0, 30.0)


def test_road_coordinates_follow_the_egos_path():
    for seed in range(4):
        sc = world.make_scene(np.random.default_rng(seed), 4.0, seed=seed, side_street=True, start_xy=(800.0, 900.0))
        f = sc.layout.frame
        for t in (0.0, 1.3, 4.0):
            xy, yaw = sc.ego_pose(t)
            s = sc.speed * t
            n = np.array([-np.sin(yaw), np.cos(yaw)])
            for lat in (-9.0, 0.0, 3.5):
                assert np.allclose(f.to_global(s, lat), xy + lat * n, atol=1e-9)
                s2, lat2 = f.to_road(xy + lat * n)
                assert s2 == pytest.approx(s, abs=1e-7) and lat2 == pytest.approx(lat, abs=1e-7)
        assert sc.layout.cross_s is not None and sc.layout.s_min < 0 < sc.speed * 4.0 < sc.layout.s_max
    straight = sm.RoadFrame((1.0, 2.0), 0.3, np.inf)
    s, lat = straight.to_road(straight.to_global(np.array([5.0, -3.0]), np.array([2.0, -1.0])))
    assert np.allclose(s, [5.0, -3.0]) and np.allclose(lat, [2.0, -1.0])


def _patch_points(cx, cy, ang_deg, size, res):
    """Global xy [h, w, 2] of get_map_mask's pixels: pixel (r, c) is local (c res - w/2, r res - h/2) rotated by the
    patch angle (its fillPoly puts pixel centres on integer canvas coordinates)."""
    n = int(round(size / res))
    r, c = np.mgrid[0:n, 0:n]
    lx, ly = c * res - size / 2, r * res - size / 2
    a = np.radians(ang_deg)
    return np.stack([cx + np.cos(a) * lx - np.sin(a) * ly, cy + np.sin(a) * lx + np.cos(a) * ly], -1)


def _grown(layout, layer, xy, d):
    s, lat = layout.frame.to_road(xy)
    out = np.zeros(s.shape, bool)
    for r in layout.layer_rects(layer):
        out |= (s >= r.s0 - d) & (s <= r.s1 + d) & (lat >= r.l0 - d) & (lat <= r.l1 + d)
    return out


def test_the_devkit_loads_the_map_and_its_masks_are_the_worlds(tmp_path):
    m, js = _map_root(tmp_path, [CURVED])
    assert set(sm.ALL_LAYERS) | {"arcline_path_3", "connectivity", "version", "canvas_edge"} == set(js)
    assert m.version == "1.3" and len(m.carpark_area) == 0 and len(m.traffic_light) == 0
    # a patch near the intersection, rotated against the street
    cx, cy = CURVED.frame.to_global(20.0, 2.0)
    ang = np.degrees(CURVED.frame.heading(20.0)) + 13.0
    res, size = 0.1, 80.0
    layers = ["drivable_area", "road_segment", "lane", "ped_crossing", "walkway", "stop_line"]
    mask = m.get_map_mask((cx, cy, size, size), ang, layers, (int(size / res), int(size / res))).astype(bool)
    xy = _patch_points(cx, cy, ang, size, res)
    for k, layer in enumerate(layers):
        exact = CURVED.layer_mask(layer, xy)
        assert exact.sum() > 500, layer
        iou = (exact & mask[k]).sum() / (exact | mask[k]).sum()
        if layer in ("drivable_area", "road_segment"):  # wide layers: IoU >= 0.99 at 0.1 m
            assert iou >= 0.99, (layer, iou)
        # every layer: the devkit's pixels differ from the world's only within 0.2 m of an edge (its fillPoly fills
        # every pixel an edge touches, after rounding the vertices to whole pixels)
        differ = exact != mask[k]
        assert not (differ & ~(_grown(CURVED, layer, xy, 0.2) & ~_grown(CURVED, layer, xy, -0.2))).any(), layer
    # an axis swap would not pass: the transposed mask is another street
    drv = CURVED.layer_mask("drivable_area", xy)
    assert (drv & mask[0].T).sum() / (drv | mask[0].T).sum() < 0.8
    # lines: every node of every divider lies on the world's line
    for layer in ("lane_divider", "road_divider"):
        for rec in getattr(m, layer):
            s, lat = CURVED.frame.to_road(np.asarray(m.extract_line(rec["line_token"]).coords))
            ok = [np.allclose(lat, ln.l0, atol=1e-6) if ln.l0 == ln.l1 else np.allclose(s, ln.s0, atol=1e-6)
                  for ln in CURVED.lines if ln.layer == layer]
            assert any(ok), (layer, rec["token"])
    # lanes: the arcline paths run along the lane centres; stop lines name their ped crossing
    for lane in m.lane:
        r = next(r for r in CURVED.layer_rects("lane") if lane["token"].endswith(f"lane-{r.key}"))
        poses = np.array(m.discretize_lanes([lane["token"]], 1.0)[lane["token"]])
        s, lat = CURVED.frame.to_road(poses[:, :2])
        if r.meta["along"] == "s":
            assert np.allclose(lat, (r.l0 + r.l1) / 2, atol=1e-3) and np.ptp(s) == pytest.approx(r.s1 - r.s0, abs=1e-3)
        else:
            assert np.allclose(s, (r.s0 + r.s1) / 2, atol=1e-3) and np.ptp(lat) == pytest.approx(r.l1 - r.l0, abs=1e-3)
    for st in m.stop_line:
        assert st["stop_line_type"] == "PED_CROSSING" and len(st["cue"]) == 1 and st["cue"][0]["token"] in {
            p["token"] for p in m.ped_crossing}


def test_scenes_of_one_location_lie_on_disjoint_parts_of_its_map():
    from visionpad.synth.writer import LOCATIONS, scene_origin

    n, seconds = 24, 6.0
    boxes = []
    for idx in range(0, n, len(LOCATIONS)):   # the scenes of the first location
        sc = world.make_scene(np.random.default_rng([0, idx]), seconds, seed=idx, cross_traffic=2,
                              start_xy=scene_origin(idx, n, seconds))
        js = sm.empty_map()
        sm.add_scene(js, sc.layout, lambda *p: "x")
        xy = np.array([[nd["x"], nd["y"]] for nd in js["node"]])
        objects = sc.center0[:, :2]
        lo, hi = np.minimum(xy.min(0), objects.min(0)), np.maximum(xy.max(0), objects.max(0))
        boxes.append((lo, hi))
    for a in range(len(boxes)):
        for b in range(a + 1, len(boxes)):
            (lo1, hi1), (lo2, hi2) = boxes[a], boxes[b]
            assert np.any(hi1 < lo2) or np.any(hi2 < lo1), (a, b)


def test_the_ground_shows_the_map():
    L, f = CURVED, CURVED.frame
    c = L.cross_s
    pts = {  # (s, lat) -> expected surface
        "asphalt": ((50.0, -3.5), sm.ASPHALT), "dash": ((L.s_min + 1.0, sm.LANE_DIVIDER_LAT_M), sm.PAINT_WHITE),
        "gap": ((L.s_min + 4.0, sm.LANE_DIVIDER_LAT_M), sm.ASPHALT), "yellow": ((60.0, sm.ROAD_DIVIDER_LAT_M), sm.PAINT_YELLOW),
        "sidewalk": ((60.0, 8.5), sm.SIDEWALK), "terrain": ((60.0, 14.0), sm.TERRAIN),
        "zebra bar": ((c - 6.0, -6.9), sm.PAINT_WHITE), "zebra gap": ((c - 6.0, -6.2), sm.ASPHALT),
        "stop line": ((c - 8.75, -2.0), sm.PAINT_WHITE), "side street": ((c + 2.0, 30.0), sm.ASPHALT),
        "side walk": ((c + 5.0, 30.0), sm.SIDEWALK), "side centre line": ((c, 30.0), sm.PAINT_YELLOW),
    }
    xy = np.array([f.to_global(*sl) for sl, _ in pts.values()])
    got = L.surface(xy)
    assert {k: int(g) for k, g in zip(pts, got)} == {k: v for k, (_, v) in pts.items()}
    # the dashes repeat every 6 m; zebra bars alternate every 0.5 m across the main street
    s = L.s_min + np.arange(0.25, 30.0, 0.5)
    dash = L.surface(f.to_global(s, np.full_like(s, sm.LANE_DIVIDER_LAT_M))) == sm.PAINT_WHITE
    assert np.array_equal(dash, np.mod(s - L.s_min, 6.0) < 3.0)
    # Occ3D's ground: driveable surface = drivable area (zebras included), sidewalk = walkway
    from visionpad.occupancy import classes as oc
    from visionpad.synth.occupancy import ground_label

    sc = world.Scene(0, 0, np.zeros(2), 0, *([np.zeros((0, 3))] * 2), np.zeros(0), np.zeros((0, 3)), np.zeros(0, int),
                     np.zeros((0, 3)), 0, 1, L)
    lab = ground_label(sc, xy)
    want = {sm.ASPHALT: oc.DRIVEABLE_SURFACE, sm.PAINT_WHITE: oc.DRIVEABLE_SURFACE, sm.PAINT_YELLOW: oc.DRIVEABLE_SURFACE,
            sm.SIDEWALK: oc.SIDEWALK, sm.TERRAIN: oc.TERRAIN}
    assert lab.tolist() == [want[v] for _, v in pts.values()]
    # and the images: paint is brighter than asphalt, sidewalk lighter than asphalt, terrain greener than both
    rgb = raycast.ground_colour(sc, xy)
    b = dict(zip(pts, rgb))
    assert b["dash"].mean() > 2 * b["gap"].mean() and b["sidewalk"].mean() > 1.5 * b["asphalt"].mean()
    assert b["terrain"][1] > b["terrain"][2] and b["yellow"][0] > 2 * b["yellow"][2]


def test_the_written_world_has_its_map_and_the_ego_drives_on_the_road(nusc, synth_root):
    from nuscenes.map_expansion.map_api import NuScenesMap

    locations = {nusc.get("log", s["log_token"])["location"] for s in nusc.scene}
    with contextlib.redirect_stdout(io.StringIO()):
        maps = {loc: NuScenesMap(str(synth_root), loc) for loc in locations}
    for s in nusc.sample:
        loc = nusc.get("log", nusc.get("scene", s["scene_token"])["log_token"])["location"]
        ego = nusc.get("ego_pose", nusc.get("sample_data", s["data"]["CAM_FRONT"])["ego_pose_token"])
        on = maps[loc].layers_on_point(ego["translation"][0], ego["translation"][1])
        assert on["drivable_area"] and on["road_segment"] and not on["walkway"], on
        # on a lane, or in an intersection (which has no lanes)
        assert on["lane"] or maps[loc].get("road_segment", on["road_segment"])["is_intersection"], on


def test_a_side_street_only_removes_what_stands_in_it():
    """With a side street (and no crossing traffic) every object is one of the street-less world's, and every object
    that goes is a building, parked car or off-road object inside the side street's band."""
    for seed in range(6):
        for all_classes in (False, True):
            plain = world.make_scene(np.random.default_rng(seed), 4.0, seed=seed, all_classes=all_classes)
            side = world.make_scene(np.random.default_rng(seed), 4.0, seed=seed, all_classes=all_classes,
                                    side_street=True)
            key = lambda sc: {tuple(np.round(np.r_[c, w, sc.kind[i]], 6)) for i, (c, w) in
                              enumerate(zip(sc.center0, sc.size_wlh))}
            kept, base = key(side), key(plain)
            assert kept <= base and len(kept) < len(base)
            s, lat = side.layout.frame.to_road(
                np.array([k[:2] for k in base - kept]))
            half = np.array([max(k[3], k[4]) / 2 for k in base - kept])   # half the longer footprint side
            near = np.abs(s - side.layout.cross_s) < sm.CROSS_HALF_WIDTH_M + half + 0.5
            assert near.all() and (np.abs(lat) > 5.0).all(), (seed, all_classes)
