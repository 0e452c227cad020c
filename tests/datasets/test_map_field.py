"""The map field: masks drawn after the BEV augmentation are the world's map seen from the augmented frame; the
derived layers (UniAD's contour and crossing edges) lie where the world's edges are."""

import numpy as np
import pytest

from visionpad.datasets import AdjacentFrameDataset, AugmentConfig, MapLayers
from visionpad.map.canvas import CANVASES, parse_canvas
from visionpad.map.classes import BEVFUSION_CLASSES, MAP_CLASSES

from tests.prep.test_map_prep import keyframe_rows, layout_of

GRID = ((-24.0, -24.0, -1.0), (24.0, 24.0, 7.0))


def test_masks_after_rotation_and_mirror_are_the_worlds_map(shards, synth_root):
    """The exact rule (``centre-inside``) after a BEV rotation and a mirror is the world's analytic map: the vectors
    are moved, then drawn."""
    canvas = CANVASES["bevfusion"]
    ds = AdjacentFrameDataset(str(shards), offsets=(), augment=AugmentConfig(bev_rot_deg=40.0, bev_flip=True),
                              fields=(MapLayers(canvas, *GRID, "centre-inside"),), seed=5)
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
                # points where UniAD's patch (102.4 m, kept 0.2 m inside) cut the line lie on its border instead
                border = np.isclose(np.abs(p), 51.0, atol=1e-3).any(1)
                assert (np.abs(p) <= 51.0 + 1e-3).all()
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


def test_published_masks_through_the_dataset_equal_load_bev_segmentation(shards, synth_root, nusc):
    """Unaugmented key frames of the synthetic world: the dataset's masks (the default rule) are BEVFusion's
    ``LoadBEVSegmentation`` of the same frame at the reference pose, cell for cell."""
    from tests.map.test_published_masks import _lines_shapely2, bevfusion_gt
    from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer

    canvas = CANVASES["bevfusion"]
    ds = AdjacentFrameDataset(str(shards), offsets=(), fields=(MapLayers(canvas, *GRID),))
    rows = {r["sample_token"]: r for r in keyframe_rows(shards)}
    maps, bev = {}, [MAP_CLASSES.index(c) for c in BEVFUSION_CLASSES]
    mp = pytest.MonkeyPatch()
    mp.setattr(NuScenesMapExplorer, "mask_for_lines", staticmethod(_lines_shapely2))
    try:
        checked = 0
        for sample in ds:
            row = rows[sample["sample_token"]]
            loc = row["map_location"]
            maps.setdefault(loc, NuScenesMap(str(synth_root), loc))
            P = np.asarray(row["map_T_global_ref"]).reshape(4, 4)
            want = bevfusion_gt(maps[loc], P[0, 3], P[1, 3], np.arctan2(P[1, 0], P[0, 0]), canvas)
            got = sample["map"]["masks"].numpy()[bev]
            for k, c in enumerate(BEVFUSION_CLASSES):
                assert np.array_equal(got[k], want[k]), (c, int((got[k] != want[k]).sum()), int(want[k].sum()))
            checked += 1
            if checked == 4:
                break
    finally:
        mp.undo()
    assert checked == 4


def test_shards_prepared_before_the_uniad_contour_still_load_with_a_notice(shards, tmp_path, caplog):
    import json
    import shutil

    old = tmp_path / "old"
    shutil.copytree(shards, old)
    idx = json.loads((old / "index.json").read_text())
    assert idx["map"]["contour"] == "uniad:102.4"
    del idx["map"]["contour"]                   # as an index written before the field existed
    (old / "index.json").write_text(json.dumps(idx))
    with caplog.at_level("WARNING"):
        ds = AdjacentFrameDataset(str(old), offsets=(), fields=(MapLayers(CANVASES["bevfusion"], *GRID),))
        sample = next(iter(ds))
    assert "prepared before UniAD's contours" in caplog.text
    assert sample["map"]["masks"][MAP_CLASSES.index("contour")].sum() > 0
    caplog.clear()
    with caplog.at_level("WARNING"):
        AdjacentFrameDataset(str(shards), offsets=(), fields=(MapLayers(CANVASES["bevfusion"], *GRID),))
    assert "prepared before" not in caplog.text
