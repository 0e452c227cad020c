"""Map rasterisation (the centre-inside rule) against a shapely oracle, UniAD's overlap filter against a loop, and both
protocols' IoU against hand-computed values."""

import numpy as np
import pytest

from visionpad.map.canvas import CANVASES, Canvas, parse_canvas
from visionpad.map.classes import BEVFUSION_CLASSES, UNIAD_THINGS
from visionpad.map.metrics import BEVFUSION_THRESHOLDS, BevfusionIoU, UniadIoU
from visionpad.map.raster import MapElement, rasterize, reference_mask, transform_elements
from visionpad.map.targets import channel_masks, uniad_thing_masks


def _star(rng, centre, r0, r1, n):
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(r0, r1, n)
    return centre + np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)


def test_canvases_are_the_public_ones_and_parse():
    assert CANVASES["bevfusion"].dims == (200, 200) and CANVASES["bevfusion"].cell == 0.5
    assert CANVASES["uniad"].dims == (200, 200) and CANVASES["uniad"].x_max - CANVASES["uniad"].x_min == pytest.approx(102.4)
    c = parse_canvas("25:0.25")
    assert c.dims == (200, 200) and c.centres()[0, 0].tolist() == [-24.875, -24.875]
    assert c.centres()[10, 3].tolist() == [-24.875 + 10 * 0.25, -24.875 + 3 * 0.25]   # [X, Y]: x first
    for bad in ("huge", "10:0.3", "-5:1", "5"):
        with pytest.raises(ValueError, match="map canvas"):
            parse_canvas(bad)
    inside = CANVASES["bevfusion"].inside((-24.0, -24.0, 0), (24.0, 24.0, 1))
    assert inside.sum() == 96 * 96 and inside[52, 52] and not inside[51, 52]


def test_polygons_with_holes_and_lines_match_the_shapely_oracle():
    rng = np.random.default_rng(0)
    for trial in range(12):
        cell = rng.choice([0.1, 0.37, 0.5])
        canvas = Canvas(-12.0, 13.0 + cell * 7, -9.0, 11.0, cell) if trial % 2 else parse_canvas("12:" + str(cell))
        outer = _star(rng, rng.uniform(-3, 3, 2), 4.0, 9.0, 9)
        hole = _star(rng, outer.mean(0), 0.5, 1.5, 5)
        els = [MapElement("walkway", "a", (outer, hole)),
               MapElement("stop_line", "b", (_star(rng, rng.uniform(-8, 8, 2), 0.2, 3.0, 4),)),
               MapElement("road_divider", "c", (rng.uniform(-15, 15, (6, 2)),)),
               MapElement("contour", "d", (rng.uniform(-10, 10, (2, 2)),))]
        for layers in (("walkway",), ("stop_line",), ("walkway", "stop_line"), ("road_divider", "contour")):
            for width in (2, 3.5):
                ours = rasterize(els, canvas, layers, width)
                ref = reference_mask(els, canvas, layers, width)
                # exact up to cells whose centre is on an edge within float round-off
                assert (ours != ref).sum() <= 2, (trial, layers, (ours != ref).sum(), ref.sum())
        assert rasterize(els, canvas, ("walkway",), 2).sum() > 0


def test_a_rectangle_fills_exactly_its_cell_centres():
    canvas = Canvas(0.0, 10.0, 0.0, 10.0, 1.0)    # centres at 0.5, 1.5, ...
    rect = np.array([[2.0, 3.0], [6.0, 3.0], [6.0, 5.0], [2.0, 5.0]])  # x 2-6, y 3-5
    m = rasterize([MapElement("walkway", "", (rect,))], canvas, ("walkway",), 2)
    want = np.zeros((10, 10), np.uint8)
    want[2:6, 3:5] = 1                             # x centres 2.5..5.5, y centres 3.5, 4.5
    assert np.array_equal(m, want)
    line = [MapElement("road_divider", "", (np.array([[0.0, 5.0], [10.0, 5.0]]),))]
    m = rasterize(line, canvas, ("road_divider",), 2)
    assert np.array_equal(np.nonzero(m.any(0))[0], [4, 5]) and m.sum() == 20   # centres 4.5, 5.5: within 1 cell
    # moved by a rigid motion, the vectors land where the motion puts them
    T = np.eye(4)
    T[:2, 3] = [1.0, -2.0]
    moved = transform_elements([MapElement("walkway", "", (rect,))], T)
    assert np.array_equal(rasterize(moved, canvas, ("walkway",), 2), np.roll(np.roll(want, 1, 0), -2, 1))


def test_uniad_overlap_filter_matches_a_loop():
    canvas = parse_canvas("10:0.5")
    rng = np.random.default_rng(3)
    els = [MapElement(layer, "", (rng.uniform(-10, 10, (4, 2)),))
           for layer in ("road_divider", "lane_divider", "ped_crossing_edge", "contour") for _ in range(2)]
    got = uniad_thing_masks(els, canvas, rule="centre-inside")
    layers = {"divider": ("road_divider", "lane_divider"), "ped_crossing_edge": ("ped_crossing_edge",),
              "contour": ("contour",)}
    thin = [reference_mask(els, canvas, layers[c], 2) for c in UNIAD_THINGS]
    wide = [reference_mask(els, canvas, layers[c], 6) for c in UNIAD_THINGS]
    want = [m.copy() for m in thin]
    X, Y = canvas.dims
    for c in (2, 1):                   # higher classes clear the lower ones where they lie (drawn 4 cells wider)
        for i in range(X):
            for j in range(Y):
                if wide[c][i, j]:
                    for lower in range(c):
                        want[lower][i, j] = 0
    assert np.array_equal(got, np.stack(want))
    assert got[0].sum() < thin[0].sum()   # the filter did remove divider cells
    ch = channel_masks(els, canvas, "centre-inside")
    assert np.array_equal(uniad_thing_masks(els, canvas, ch, "centre-inside"), got)  # the shared-channel path


def _iou_loops(prob, gt, t):
    """TP / (TP + FP + FN) by a loop over the cells."""
    tp = fp = fn = 0
    for p, g in zip(prob.ravel(), gt.ravel()):
        tp += p >= t and g
        fp += p >= t and not g
        fn += p < t and g
    return tp / (tp + fp + fn)


def test_bevfusion_iou_ground_truth_shift_thresholds_and_absent_classes():
    K = len(BEVFUSION_CLASSES)
    gt = np.zeros((K, 20, 20), bool)
    gt[0, 4:10, 5:15] = True                     # a 6 x 10 block
    gt[5, 2:3, :] = True
    m = BevfusionIoU()
    m.add(gt.astype(np.float32), gt)
    r = m.result()
    assert r["iou_per_class"]["drivable_area"] == 1.0 and r["iou_per_class"]["divider"] == 1.0
    assert r["iou_per_class"]["walkway"] is None and set(r["absent_classes"]) == {"ped_crossing", "walkway",
                                                                               "stop_line", "carpark_area"}
    assert r["miou"] == 1.0 and r["miou_bevfusion_script"] == pytest.approx(2 / 6)
    # a one-cell shift along x: IoU = 5 * 10 / (7 * 10)
    m = BevfusionIoU()
    m.add(np.roll(gt, 1, axis=1).astype(np.float32), gt)
    assert m.result()["iou_per_class"]["drivable_area"] == pytest.approx(50 / 70)
    # thresholds: the best one wins, each is TP / (TP + FP + FN) summed over frames; a loop is the reference
    rng = np.random.default_rng(1)
    probs = [rng.uniform(0, 1, (K, 20, 20)) * 0.5 + 0.5 * gt for _ in range(3)]
    m = BevfusionIoU()
    for p in probs:
        m.add(p, gt)
    r = m.result()
    P, G = np.stack(probs), np.stack([gt] * 3)
    for k in (0, 5):
        ious = [_iou_loops(P[:, k], G[:, k], t) for t in BEVFUSION_THRESHOLDS]
        name = BEVFUSION_CLASSES[k]
        assert r["per_class"][name]["iou_at"]["0.35"] == pytest.approx(ious[0])
        assert r["iou_per_class"][name] == pytest.approx(max(ious))
    # a valid mask restricts the scored cells
    valid = np.zeros((20, 20), bool)
    valid[:, :10] = True
    m = BevfusionIoU()
    m.add(np.roll(gt, 1, axis=2).astype(np.float32), gt, valid)   # shifted along y, scored on y < 10
    assert m.result()["iou_per_class"]["drivable_area"] == pytest.approx(6 * 4 / (6 * 5))  # y 5-9 vs 6-9


def test_uniad_lanes_iou_is_the_union_of_the_things_summed_over_frames():
    things = np.zeros((3, 10, 10), bool)
    things[0, 2, :] = True
    things[2, :, 7] = True
    drivable = np.zeros((10, 10), bool)
    m = UniadIoU()
    m.add(things.astype(np.float32), drivable.astype(np.float32), things, drivable)
    r = m.result()
    assert r["iou"]["lanes"] == 1.0 and r["iou"]["divider"] == 1.0 and r["iou"]["contour"] == 1.0
    assert r["iou"]["drivable"] is None and r["iou"]["ped_crossing_edge"] is None
    assert set(r["absent_classes"]) == {"drivable", "ped_crossing_edge"}
    # frame 2: the prediction shifted one cell in x: the divider row misses, the contour column matches
    m.add(np.roll(things, 1, axis=1).astype(np.float32) * 0.9, drivable.astype(np.float32), things, drivable)
    r = m.result()
    union_gt = things.any(0)
    shifted = np.roll(things, 1, axis=1).any(0)
    inter = 19 + (shifted & union_gt).sum()
    union = 19 + (shifted | union_gt).sum()
    assert r["iou"]["lanes"] == pytest.approx(inter / union)
    assert r["intersection"]["lanes"] == inter and r["union"]["lanes"] == union
    # below the 0.5 threshold nothing is predicted
    m2 = UniadIoU()
    m2.add(things.astype(np.float32) * 0.5, drivable.astype(np.float32), things, drivable)
    assert m2.result()["iou"]["lanes"] == 0.0
