"""The map field: masks drawn after the BEV augmentation are the world's map seen from the augmented frame; the
derived layers (UniAD's contour and crossing edges) lie where the world's edges are."""

import numpy as np
import pytest

from visionpad.datasets import AdjacentFrameDataset, AugmentConfig, MapLayers
from visionpad.map.canvas import CANVASES, parse_canvas
from visionpad.map.classes import MAP_CLASSES

from tests.prep.test_map_prep import keyframe_rows, layout_of

GRID = ((-24.0, -24.0, -1.0), (24.0, 24.0, 7.0))


def test_masks_after_rotation_and_mirror_are_the_worlds_map(shards, synth_root):
    canvas = CANVASES["bevfusion"]
    ds = AdjacentFrameDataset(str(shards), offsets=(), augment=AugmentConfig(bev_rot_deg=40.0, bev_flip=True),
                              fields=(MapLayers(canvas, *GRID),), seed=5)
    checked, flipped = 0, 0
    for sample in ds:
        m = sample["map"]
        assert m["masks"].shape == (len(MAP_CLASSES), 200, 200) and m["uniad_things"].shape == (3, 200, 200)
        assert int(m["in_grid"].sum()) == 96 * 96
        lay = layout_of(synth_root, sample["scene_name"])
        T = sample["T_global_ego"][0].numpy()                 # the augmented reference pose
        flipped += np.linalg.det(T[:3, :3]) < 0
        c = canvas.centres().reshape(-1, 2)
        xy = (np.concatenate([c, np.zeros((len(c), 1)), np.ones((len(c), 1))], 1) @ T.T)[:, :2].reshape(200, 200, 2)
        for name in ("drivable_area", "walkway", "ped_crossing", "stop_line"):
            exact = lay.layer_mask(name, xy)
            got = m["masks"][MAP_CLASSES.index(name)].numpy().astype(bool)
            if exact.sum() == 0:
                assert got.sum() == 0
                continue
            # exact up to centres within float32 / chord round-off (~1 mm) of an edge
            assert (exact != got).sum() <= max(2, 0.01 * (exact | got).sum()), (name, sample["sample_token"])
        # the dividers: 2 cells wide around the world's lines
        s, lat = lay.frame.to_road(xy)
        band = np.zeros((200, 200), bool)
        for ln in lay.lines:
            if ln.l0 == ln.l1:   # along the street, and across it (the side street's centre line)
                band |= (np.abs(lat - ln.l0) <= 0.5 - 1e-3) & (s >= ln.s0 + 0.5) & (s <= ln.s1 - 0.5)
            else:
                lo, hi = sorted((ln.l0, ln.l1))
                band |= (lay.frame.metric_along(s - ln.s0, lat) <= 0.5 - 1e-3) & (lat >= lo + 0.5) & (lat <= hi - 0.5)
        got = m["masks"][MAP_CLASSES.index("divider")].numpy().astype(bool)
        assert got[band].all() and got.sum() <= 1.05 * band.sum() + 50  # + the round ends
        checked += 1
        if checked == 6:
            break
    assert checked == 6 and 0 < flipped < 6


def test_contour_and_crossing_edges_lie_on_the_worlds_edges(shards, synth_root):
    from visionpad.synth import street_map as sm

    for row in keyframe_rows(shards)[::3]:
        lay = layout_of(synth_root, row["scene_name"])
        T = np.asarray(row["map_T_global_ref"]).reshape(4, 4)
        c = lay.cross_s
        for e in row["map_elements"]:
            if e["layer"] not in ("contour", "ped_crossing_edge"):
                continue
            p = np.asarray(e["rings"][0], np.float64).reshape(-1, 2)
            s, lat = lay.frame.to_road(p @ T[:2, :2].T + T[:2, 3])
            if e["layer"] == "contour":   # the boundary of the roads: the kerb, the side street's edges, the ends
                on = np.isclose(np.abs(lat), sm.ROAD_HALF_WIDTH_M, atol=1e-3) | np.isclose(s, lay.s_min, atol=1e-3) | \
                    np.isclose(s, lay.s_max, atol=1e-3)
                if c is not None:
                    on |= np.isclose(np.abs(s - c), sm.CROSS_ROAD_HALF_M, atol=1e-3) | \
                        np.isclose(np.abs(lat), sm.SIDE_STREET_LEN_M, atol=1e-3)
                # points where the patch cut the line lie on the patch border instead
                border = np.isclose(np.abs(p), 75.0, atol=1e-3).any(1)
                assert (on | border).all(), row["sample_token"]
            else:                         # the long edges of a zebra
                crossings = lay.layer_rects("ped_crossing")
                inside = [np.all(s >= r.s0 - 1e-3) & np.all(s <= r.s1 + 1e-3) & np.all(lat >= r.l0 - 1e-3) &
                          np.all(lat <= r.l1 + 1e-3) for r in crossings]
                assert any(inside), row["sample_token"]
                r = crossings[int(np.argmax(inside))]
                long_side = (np.isclose(lat, r.l0, atol=1e-3) | np.isclose(lat, r.l1, atol=1e-3)) if \
                    r.s1 - r.s0 < r.l1 - r.l0 else (np.isclose(s, r.s0, atol=1e-3) | np.isclose(s, r.s1, atol=1e-3))
                assert long_side.all()


def test_a_canvas_beyond_the_stored_patch_is_refused(shards):
    with pytest.raises(ValueError, match=r"canvas reaches 84.9 m .* \+-75 m"):
        AdjacentFrameDataset(str(shards), offsets=(), fields=(MapLayers(parse_canvas("60:0.5"), *GRID),))
