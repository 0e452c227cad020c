"""Occ3D labels through prep (--occ-root) and the dataset: exact round trip, listed gaps, named errors, and the
labels' frame (they move with the BEV augmentation and sit on the annotated boxes)."""

import json

import numpy as np
import pytest

from visionpad.datasets import AdjacentFrameDataset, AugmentConfig
from visionpad.occupancy import classes as oc
from visionpad.occupancy.labels import OccLabels, labels_path, read_labels, write_labels
from visionpad.prep import PrepError, PrepOptions, run_prep
from visionpad.datasets import Boxes, Occupancy


def _keyframes(nusc):
    name = {s["token"]: s["name"] for s in nusc.scene}
    return [(name[s["scene_token"]], s["token"]) for s in nusc.sample]


def _hand_labels(i):
    sem = np.full(oc.OCC3D_DIMS, oc.FREE, np.uint8)
    cam = np.zeros(oc.OCC3D_DIMS, bool)
    lid = np.zeros(oc.OCC3D_DIMS, bool)
    sem[100, 100, 2], sem[101, 100, 3], sem[5, 7, 9] = oc.DRIVEABLE_SURFACE, oc.CAR, (i % 16) + 1
    cam[100, 100, 2] = cam[101, 100, 3] = cam[100, 101, 3] = True
    lid[5, 7, 9] = True
    return OccLabels(sem, lid, cam)


def test_hand_written_occ3d_folder_round_trips_exactly(det_root, det_nusc, tmp_path):
    gts = tmp_path / "occ3d" / "gts"
    kfs = _keyframes(det_nusc)
    for i, (scene, tok) in enumerate(kfs[1:]):  # the first key frame has no label file
        write_labels(labels_path(gts, scene, tok), _hand_labels(i + 1))
    out = tmp_path / "shards"
    # the parent of gts/ is accepted too
    s = run_prep(PrepOptions(dataroot=str(det_root), version="v1.0-trainval", out=str(out), occ_root=str(gts.parent)))
    assert s["occ_labelled"] == len(kfs) - 1 and s["occ_missing"] == 1
    missing = [json.loads(l) for l in (out / "occupancy_missing.jsonl").read_text().splitlines()]
    assert [m["sample_token"] for m in missing] == [kfs[0][1]]
    idx = json.loads((out / "index.json").read_text())
    # the labels' local folder is not written into a shard folder (docs/files-from-others.md); the missing file is
    # named relative to it
    assert idx["occupancy"]["labelled_keyframes"] == len(kfs) - 1 and idx["occupancy"]["root"] == ""
    assert str(gts) not in (out / "index.json").read_text() and missing[0]["expected"].endswith("labels.npz")
    assert not missing[0]["expected"].startswith("/")
    ds = AdjacentFrameDataset(str(out), offsets=(), fields=(Occupancy(),), shuffle=False)
    assert ds.num_samples == len(kfs) - 1
    want_counts = np.zeros(oc.NUM_CLASSES, np.int64)
    for smp in ds:
        i = [t for _, t in kfs].index(smp["sample_token"])
        want = _hand_labels(i)
        got = smp["occupancy"]
        assert np.array_equal(got["semantics"].numpy(), want.semantics)
        assert np.array_equal(got["mask_camera"].numpy(), want.mask_camera)
        assert np.array_equal(got["mask_lidar"].numpy(), want.mask_lidar)
        want_counts[[oc.DRIVEABLE_SURFACE, oc.CAR, oc.FREE]] += 1
    assert ds.occ_class_counts.tolist() == want_counts.tolist()  # camera-visible voxels only
    # the stored bytes are the file's bytes; the unlabelled key frame's are empty
    import pyarrow as pa

    stored = {}
    for sh in idx["shards"]:
        with pa.memory_map(str(out / sh["files"]["keyframes"]["file"])) as src:
            t = pa.ipc.open_file(src).read_all()
        for tok, data, counts in zip(t.column("sample_token").to_pylist(), t.column("occ_labels").to_pylist(),
                                     t.column("occ_class_counts").to_pylist()):
            stored[tok] = (data, counts)
    for scene, tok in kfs[1:]:
        assert stored[tok][0] == labels_path(gts, scene, tok).read_bytes()
    assert stored[kfs[0][1]] == (b"", [])
    # --strict: a missing label file is fatal, and no index is written
    with pytest.raises(PrepError, match="--strict: 1 of .* key frame\\(s\\) have no labels.npz"):
        run_prep(PrepOptions(dataroot=str(det_root), version="v1.0-trainval", out=str(tmp_path / "s2"),
                             occ_root=str(gts), strict=True))
    assert not (tmp_path / "s2" / "index.json").exists()
    # a malformed file is an error naming it (and its field)
    bad = labels_path(gts, *kfs[2])
    np.savez_compressed(bad, semantics=np.zeros((200, 200, 8), np.uint8), mask_lidar=np.zeros((200, 200, 8), np.uint8),
                        mask_camera=np.zeros((200, 200, 8), np.uint8))
    with pytest.raises(PrepError, match=rf"{bad}: field 'semantics' has shape \(200, 200, 8\)"):
        run_prep(PrepOptions(dataroot=str(det_root), version="v1.0-trainval", out=str(tmp_path / "s3"), occ_root=str(gts)))
    assert not (tmp_path / "s3" / "index.json").exists()


def test_shards_without_labels_are_refused_for_occupancy(det_shards):
    with pytest.raises(ValueError, match="no key frame with Occ3D labels .*--occ-root"):
        AdjacentFrameDataset(str(det_shards), offsets=(), fields=(Occupancy(),))


def test_synthetic_labels_sit_on_the_boxes_and_move_with_the_augmentation(occ_shards, det_root):
    aug = AugmentConfig(bev_rot_deg=30.0, bev_flip=True)
    ds = AdjacentFrameDataset(str(occ_shards), offsets=(), fields=(Occupancy(), Boxes()), augment=aug,
                              shuffle=False, seed=5)
    ctr = oc.occ3d_voxel_centres()
    checked = 0
    for smp in ds:
        lab = read_labels(labels_path(det_root / "gts", smp["scene_name"], smp["sample_token"]))
        assert np.array_equal(smp["occupancy"]["semantics"].numpy(), lab.semantics)
        T = smp["T_ref_occ"].numpy().astype(np.float64)
        b = smp["boxes"]
        for cls, cat in ((oc.CAR, "vehicle.car"), (oc.TRUCK, "vehicle.truck"), (oc.PEDESTRIAN, "human.pedestrian.adult")):
            pts = ctr[lab.semantics == cls]
            if not len(pts):
                continue
            p = pts @ T[:3, :3].T + T[:3, 3]                 # into the (augmented) reference frame
            inside = np.zeros(len(p), bool)
            for k in np.nonzero(np.array(b["category"]) == cat)[0]:
                c, s = np.cos(b["yaw"][k]), np.sin(b["yaw"][k])
                d = p - b["center"][k]
                lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
                w, l, h = b["size_wlh"][k]
                inside |= (np.abs(lx) <= l / 2 + 1e-3) & (np.abs(ly) <= w / 2 + 1e-3) & (np.abs(d[:, 2]) <= h / 2 + 1e-3)
            assert inside.all(), (smp["sample_token"], cls, int((~inside).sum()))
            checked += len(p)
    assert checked > 100


def test_cli_prep_occ_root_and_shards_info(det_root, tmp_path, capsys):
    from visionpad.cli.main import main

    out = tmp_path / "s"
    assert main(["prep", "--dataroot", str(det_root), "--version", "v1.0-trainval", "--out", str(out),
                 "--occ-root", str(det_root)]) == 0
    assert "occupancy: 15 key frame(s) labelled, 0 without labels" in capsys.readouterr().out
    assert main(["shards", "info", str(out)]) == 0
    assert "occupancy: 15 labelled key frame(s), 0 without labels (occ3d-nuscenes" in capsys.readouterr().out
    rc = main(["prep", "--dataroot", str(det_root), "--version", "v1.0-trainval", "--out", str(tmp_path / "x"),
               "--occ-root", str(tmp_path / "nowhere")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1] == f"error: --occ-root {str(tmp_path / 'nowhere')!r} is not a directory"
