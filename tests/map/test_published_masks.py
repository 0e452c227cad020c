"""The published masks drawn from the stored vectors equal, cell for cell, what the peers' own code makes:

* BEVFusion's ``LoadBEVSegmentation``: the devkit's ``NuScenesMap.get_map_mask`` on the patch at the pose, its layer
  mapping, transposed to ``[C, x, y]``;
* UniAD: its ``VectorizedLocalMap`` vectors (through the devkit's explorer) rasterised by its ``preprocess_map`` and
  rotated by its dataset's ``np.rot90(k=-1)``, and its drivable area from ``obtain_map_info``'s ``get_map_mask``, all
  written below from the published rule.

The map is written here, not the synthetic world's: every BEVFusion class (car parks too), polygons with holes and
several parts, lines that leave the patch and come back, no symmetry (a transposed or flipped axis shows), and poses
at random sub-pixel positions and angles (a vertex exactly on a rounding tie is decided by round-off in any code).
"""

import json

import cv2
import numpy as np
import pytest
from shapely import affinity, ops
from shapely.geometry import LineString, MultiLineString, MultiPolygon, box

from visionpad.datasets.fields import map_elements
from visionpad.map.canvas import CANVASES, Canvas
from visionpad.map.classes import BEVFUSION_CLASSES, MAP_CLASSES, UNIAD_THINGS
from visionpad.map.published import uniad_sample
from visionpad.map.targets import channel_masks, sample_targets, uniad_thing_masks
from visionpad.prep.map_vectors import MapPatches
from visionpad.synth.street_map import empty_map, finish_map

LOCATION = "boston-seaport"     # the devkit's get_map_mask knows the four nuScenes maps only


def _blob(rng, centre, r0, r1, n):
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(r0, r1, n)
    return np.asarray(centre) + np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)


def _rect(centre, length, width, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    half = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [length / 2, width / 2]
    return np.asarray(centre) + half @ np.array([[c, s], [-s, c]])


def write_map(root, seed=0):
    """A map expansion JSON around (500, 500): every polygon and line layer, asymmetric, with holes."""
    rng = np.random.default_rng(seed)
    js, n = empty_map(), [0]

    def tok(*parts):
        n[0] += 1
        return f"t{n[0]:06d}"

    def nodes(xy):
        out = []
        for x, y in np.asarray(xy, float):
            t = tok()
            js["node"].append({"token": t, "x": float(x), "y": float(y)})
            out.append(t)
        return out

    def polygon(ext, holes=()):
        t = tok()
        js["polygon"].append({"token": t, "exterior_node_tokens": nodes(ext),
                              "holes": [{"node_tokens": nodes(h)} for h in holes]})
        return t

    def line(xy):
        t = tok()
        js["line"].append({"token": t, "node_tokens": nodes(xy)})
        return t

    C = np.array([500.0, 500.0])
    # a drivable area of three polygons: an L of two arms (one with an island) and a loose blob
    arm1 = _rect(C + [5, -3], 90, 16, 0.31)
    arm2 = _rect(C + [-12, 20], 14, 70, 0.31)
    island = _blob(rng, C + [20, 1.5], 1.5, 3.0, 7)
    js["drivable_area"].append({"token": tok(), "polygon_tokens": [polygon(arm1, [island]), polygon(arm2),
                                                                   polygon(_blob(rng, C + [-30, -28], 4, 9, 9))]})
    for k, (c, L, W, yaw) in enumerate([(C + [5, -3], 60, 15, 0.31), (C + [-12, 25], 13, 50, 0.33),
                                         (C + [38, 9], 30, 11.5, 0.2)]):
        js["road_segment"].append({"token": tok(), "polygon_token": polygon(_rect(c, L, W, yaw)),
                                   "is_intersection": k == 0, "drivable_area_token": ""})
    for off in (-4.0, 0.0, 4.0):
        js["lane"].append({"token": tok(), "polygon_token": polygon(_rect(C + [5 - off * np.sin(0.31),
                                                                             -3 + off * np.cos(0.31)], 95, 3.7, 0.31)),
                           "lane_type": "CAR", "from_edge_line_token": "", "to_edge_line_token": "",
                           "left_lane_divider_segments": [], "right_lane_divider_segments": []})
    for c, yaw in ((C + [-6, 1], 0.31 + np.pi / 2), (C + [24, 11], 0.31 + np.pi / 2 + 0.2), (C + [-14, 12], 0.31)):
        js["ped_crossing"].append({"token": tok(), "polygon_token": polygon(_rect(c, 15.37, 3.2, yaw)),
                                   "road_segment_token": ""})
    for c in (C + [-20, -14], C + [30, -20], C + [-3, 35]):
        js["walkway"].append({"token": tok(), "polygon_token": polygon(_blob(rng, c, 3, 8, 8))})
    for c, yaw in ((C + [-10, 0], 0.31 + np.pi / 2), (C + [27, 13], 0.31 + np.pi / 2 + 0.2)):
        js["stop_line"].append({"token": tok(), "polygon_token": polygon(_rect(c, 7, 0.6, yaw)),
                                "stop_line_type": "PED_CROSSING", "ped_crossing_tokens": [],
                                "traffic_light_tokens": [], "road_block_token": ""})
    js["carpark_area"].append({"token": tok(), "polygon_token": polygon(_blob(rng, C + [-35, 10], 5, 11, 10),
                                                                        [_blob(rng, C + [-35, 10], 1, 2, 5)]),
                               "road_block_token": ""})
    js["carpark_area"].append({"token": tok(), "polygon_token": polygon(_rect(C + [15, 30], 18, 9, -0.4)),
                               "road_block_token": ""})
    t = np.linspace(-60, 60, 41)
    d = np.array([np.cos(0.31), np.sin(0.31)])
    nrm = np.array([-d[1], d[0]])
    # (lengths away from whole metres: UniAD's 1 m re-sampling keeps a line's end only below a whole metre, so a
    # line of exactly 120 m is a tie decided by round-off)
    t2 = np.linspace(-60.3, 61.1, 41)
    js["road_divider"].append({"token": tok(), "line_token": line(C + t2[:, None] * d + (1.9 + t2 ** 2 / 3000)[:, None]
                                                                  * nrm),
                               "road_segment_token": ""})
    # a lane divider that wanders out of the patch and back (its clip is several pieces)
    wav = C + t[:, None] * d + (-2.1 + 40 * np.sin(t / 25.0))[:, None] * nrm
    js["lane_divider"].append({"token": tok(), "line_token": line(wav), "lane_divider_segments": []})
    js["lane_divider"].append({"token": tok(), "line_token": line(C + [[-12, 0], [-13, 30], [-11, 55]]),
                               "lane_divider_segments": []})
    js = finish_map(js, 100.0)
    path = root / "maps" / "expansion" / f"{LOCATION}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(js))
    return root


SNAP_TIES = [True]


def _lines_shapely2(lines, mask):
    """The devkit's ``mask_for_lines`` as it runs under shapely 1.x, the version BEVFusion and UniAD pin: devkit
    1.2.0 iterates a MultiLineString directly, which shapely 2 no longer allows. With ``SNAP_TIES``, a coordinate
    within 1e-9 pixel of a whole pixel is that pixel before the int32 cast: the devkit clips a line in the global
    frame, so an end on the patch's far edge comes back as 200 +- round-off and truncates to 199 or 200 by the sign
    of that round-off; exact arithmetic says 200."""
    for ln in (lines.geoms if lines.geom_type == "MultiLineString" else [lines]):
        xy = np.asarray(list(ln.coords))
        if SNAP_TIES[0]:
            xy = np.where(np.abs(xy - np.round(xy)) < 1e-9, np.round(xy), xy)
        cv2.polylines(mask, [xy.astype(np.int32).reshape(-1, 2)], False, 1, 2)
    return mask


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer

    root = write_map(tmp_path_factory.mktemp("handmade"))
    mp = pytest.MonkeyPatch()
    mp.setattr(NuScenesMapExplorer, "mask_for_lines", staticmethod(_lines_shapely2))
    yield root, NuScenesMap(str(root), LOCATION), MapPatches(root, LOCATION)
    mp.undo()


def poses(n, seed=1):
    rng = np.random.default_rng(seed)
    return [(500 + rng.uniform(-12, 12), 500 + rng.uniform(-12, 12), rng.uniform(-np.pi, np.pi)) for _ in range(n)]


def stored(patches, x, y, yaw):
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:2, 3] = [x, y]
    return map_elements(patches.elements(T))


def bevfusion_gt(nusc_map, x, y, yaw, canvas):
    """LoadBEVSegmentation.__call__ at this pose (no augmentation), its class mapping and axis order."""
    size = (canvas.y_max - canvas.y_min, canvas.x_max - canvas.x_min)        # (patch_h from ybound, patch_w)
    mappings = {c: ["road_divider", "lane_divider"] if c == "divider" else [c] for c in BEVFUSION_CLASSES}
    layer_names = sorted({n for v in mappings.values() for n in v})
    masks = nusc_map.get_map_mask((x, y, size[0], size[1]), yaw / np.pi * 180, layer_names,
                                  canvas_size=(canvas.dims[1], canvas.dims[0]))
    masks = masks.transpose(0, 2, 1).astype(bool)
    labels = np.zeros((len(BEVFUSION_CLASSES), *canvas.dims), np.uint8)
    for k, c in enumerate(BEVFUSION_CLASSES):
        for layer in mappings[c]:
            labels[k, masks[layer_names.index(layer)]] = 1
    return labels


def uniad_gt(nusc_map, x, y, yaw, canvas):
    """UniAD's thing masks at this ego pose: VectorizedLocalMap.gen_vectorized_samples then preprocess_map (its
    semantic masks) then the dataset's rot90(k=-1); and its drivable area (obtain_map_info: get_map_mask, transposed,
    flipped, rotated)."""
    from nuscenes.map_expansion.map_api import NuScenesMapExplorer

    ex = NuScenesMapExplorer(nusc_map)
    ph, pw = canvas.y_max - canvas.y_min, canvas.x_max - canvas.x_min
    patch_box, angle = (x, y, ph, pw), yaw / np.pi * 180
    lines = [g for layer in ("road_divider", "lane_divider") for g in ex._get_layer_line(patch_box, angle, layer)]
    # get_ped_crossing_line: the two longest edges of each crossing, clipped, moved to the patch frame
    patch = NuScenesMapExplorer.get_patch_coord(patch_box, angle)
    peds = []
    for rec in nusc_map.ped_crossing:
        xy = np.array(ex.extract_polygon(rec["polygon_token"]).exterior.xy)
        dist = np.square(xy[:, 1:] - xy[:, :-1]).sum(0)
        for i in np.argsort(dist)[-2:]:
            ln = LineString(list(zip(xy[0, i:i + 2], xy[1, i:i + 2]))).intersection(patch)
            if not ln.is_empty:
                ln = affinity.rotate(ln, -angle, origin=(x, y), use_radians=False)
                peds.append(affinity.affine_transform(ln, [1.0, 0.0, 0.0, 1.0, -x, -y]))
    # poly_geoms_to_vectors
    roads = ops.unary_union(ex._get_layer_polygon(patch_box, angle, "road_segment"))
    lanes = ops.unary_union(ex._get_layer_polygon(patch_box, angle, "lane"))
    union = ops.unary_union([roads, lanes])
    union = union if union.geom_type == "MultiPolygon" else MultiPolygon([union])
    inner = box(-pw / 2 + 0.2, -ph / 2 + 0.2, pw / 2 - 0.2, ph / 2 - 0.2)
    contours = []
    from shapely.geometry import LinearRing
    for ring, want_ccw in [(p.exterior, False) for p in union.geoms] + [(h, True) for p in union.geoms
                                                                        for h in p.interiors]:
        if ring.is_ccw != want_ccw:
            ring = LinearRing(list(ring.coords)[::-1])
        piece = ring.intersection(inner)
        contours.append(ops.linemerge(piece) if isinstance(piece, MultiLineString) else piece)

    def vectors(geoms):   # _one_type_line_geom_to_vectors with sample_pts_from_line(sample_dist=1)
        out = []
        for g in geoms:
            for single in (g.geoms if g.geom_type == "MultiLineString" else [g]) if not g.is_empty else []:
                out.append(uniad_sample(single))
        return out

    def class_mask(vecs, thickness):   # line_geom_to_mask
        m = np.zeros((canvas.dims[1], canvas.dims[0]), np.uint8)
        local = box(-pw / 2, -ph / 2, pw / 2, ph / 2)
        for pts in vecs:
            if len(pts) < 2:
                continue
            ln = LineString(pts).intersection(local)
            for single in (ln.geoms if ln.geom_type == "MultiLineString" else [ln]) if not ln.is_empty else []:
                ln2 = affinity.affine_transform(single, [1.0, 0.0, 0.0, 1.0, pw / 2, ph / 2])
                ln2 = affinity.scale(ln2, xfact=canvas.dims[0] / pw, yfact=canvas.dims[1] / ph, origin=(0, 0))
                c = np.asarray(list(ln2.coords), np.int32).reshape(-1, 2)
                if len(c) >= 2:
                    cv2.polylines(m, [c], False, color=1, thickness=thickness)
        return m

    vec = [vectors(lines), vectors(peds), vectors(contours)]
    inst = np.stack([class_mask(v, 2) for v in vec])
    filt = np.stack([class_mask(v, 6) for v in vec])
    for c in range(2, -1, -1):           # overlap_filter
        inst[:c][np.repeat((filt[c] != 0)[None], c, axis=0)] = 0
    things = np.rot90(inst != 0, k=-1, axes=(1, 2))
    # obtain_map_info's drivable area with its patch at this pose: get_map_mask, transposed to [x, y] (UniAD takes
    # it at the LIDAR_TOP sensor's yaw and turns it back with a flip and a rotation: the same axes as its things,
    # on a pixel lattice rotated by 90 degrees; here the lattice of the pose, the one its things are drawn on)
    drivable = nusc_map.get_map_mask(patch_box, angle, ["drivable_area"], canvas_size=(canvas.dims[1],
                                                                                       canvas.dims[0]))
    return things, drivable[0].T


def from_uniad_axes(m):
    """UniAD's rotated masks [..., a, b] back to our [x, y] axes: undo rot90(k=-1), then the devkit's transpose."""
    return np.swapaxes(np.rot90(m, k=1, axes=(-2, -1)), -2, -1)


def test_bevfusion_masks_equal_load_bev_segmentation_cell_for_cell(world):
    _, nusc_map, patches = world
    canvas = CANVASES["bevfusion"]
    bev_idx = [MAP_CLASSES.index(c) for c in BEVFUSION_CLASSES]
    seen = np.zeros(len(BEVFUSION_CLASSES), int)
    for x, y, yaw in poses(6):
        want = bevfusion_gt(nusc_map, x, y, yaw, canvas)
        got = channel_masks(stored(patches, x, y, yaw), canvas)[bev_idx]
        for k, c in enumerate(BEVFUSION_CLASSES):
            assert np.array_equal(got[k], want[k]), (c, int((got[k] != want[k]).sum()), int(want[k].sum()))
        seen += want.reshape(len(BEVFUSION_CLASSES), -1).sum(1) > 0
    assert (seen > 0).all(), dict(zip(BEVFUSION_CLASSES, seen))     # every class, car parks included
    # the layout is asymmetric: a transposed or mirrored mask would not pass
    assert not np.array_equal(want, want.transpose(0, 2, 1)) and not np.array_equal(want, want[:, ::-1])


def test_without_tie_snapping_the_devkit_differs_only_at_the_far_edges(world):
    """The devkit's own round-off moves a line's clipped end on the far edges by one pixel (see _lines_shapely2):
    every other cell is equal."""
    _, nusc_map, patches = world
    canvas = CANVASES["bevfusion"]
    k, differing = MAP_CLASSES.index("divider"), 0
    SNAP_TIES[0] = False
    try:
        for x, y, yaw in poses(6):
            want = bevfusion_gt(nusc_map, x, y, yaw, canvas)[BEVFUSION_CLASSES.index("divider")]
            got = channel_masks(stored(patches, x, y, yaw), canvas)[k]
            d = np.argwhere(got != want)
            differing += len(d)
            assert ((d[:, 0] >= canvas.dims[0] - 3) | (d[:, 1] >= canvas.dims[1] - 3)).all(), d
    finally:
        SNAP_TIES[0] = True
    assert differing > 0       # the wandering divider crosses a far edge in these poses: the case is exercised


def test_uniad_masks_equal_its_rasterisation_cell_for_cell(world):
    _, nusc_map, patches = world
    canvas = CANVASES["uniad"]
    for x, y, yaw in poses(6, seed=2):
        els = stored(patches, x, y, yaw)
        things_u, drivable_u = uniad_gt(nusc_map, x, y, yaw, canvas)
        channels, things = sample_targets(els, canvas)
        want = from_uniad_axes(things_u.astype(np.uint8))
        for k, c in enumerate(UNIAD_THINGS):
            assert want[k].sum() > 0, c
            assert np.array_equal(things[k], want[k]), (c, int((things[k] != want[k]).sum()), int(want[k].sum()))
        assert np.array_equal(things, uniad_thing_masks(els, canvas))
        assert np.array_equal(channels[MAP_CLASSES.index("drivable_area")], drivable_u)


def test_the_centre_inside_rule_is_thinner_than_the_published_one(world):
    _, _, patches = world
    canvas = CANVASES["bevfusion"]
    els = stored(patches, *poses(1)[0])
    # the published masks' pixel centres sit at x_min + i * cell: the exact rule on a canvas of those centres
    h = canvas.cell / 2
    centred = Canvas(canvas.x_min - h, canvas.x_max - h, canvas.y_min - h, canvas.y_max - h, canvas.cell)
    pub, exact = channel_masks(els, canvas), channel_masks(els, centred, "centre-inside")
    for k, c in enumerate(MAP_CLASSES):
        if exact[k].any() and c not in ("divider", "ped_crossing_edge", "contour"):
            # polygons: nearly a subset (a rounded vertex can move an edge inward by up to half a pixel) ...
            assert (exact[k] & ~pub[k]).sum() <= max(2, 0.02 * exact[k].sum()), c
            assert pub[k].sum() > exact[k].sum(), c                           # ... of a wider mask
        elif exact[k].any():   # lines: wider (their vertices are truncated, so they also move by up to a pixel)
            assert pub[k].sum() > 1.2 * exact[k].sum(), c
    with pytest.raises(ValueError, match="centre-inside"):
        channel_masks(els, canvas, "bevfusion")
