"""The Occ3D labels.npz reader and the Occ3D metric, against hand-built arrays and brute-force counts."""

import io

import numpy as np
import pytest

from visionpad.occupancy.loss import lovasz_softmax
from visionpad.occupancy.classes import CAR, DRIVEABLE_SURFACE, FREE, MANMADE, NUM_CLASSES, OCC3D_DIMS, PEDESTRIAN
from visionpad.occupancy.labels import OccLabelError, OccLabels, decode_labels, encode_labels, read_labels, write_labels
from visionpad.occupancy.metrics import confusion, scores


def _labels(seed=0):
    rng = np.random.default_rng(seed)
    sem = np.full(OCC3D_DIMS, FREE, np.uint8)
    sem[:, :, 2] = DRIVEABLE_SURFACE
    sem[100:104, 90:92, 3:7] = CAR
    sem[10:12, 10:12, 3:8] = PEDESTRIAN
    sem[150:200, 0:5, :] = MANMADE
    cam = rng.random(OCC3D_DIMS) < 0.6
    lidar = rng.random(OCC3D_DIMS) < 0.5
    return OccLabels(sem, lidar, cam)


def test_labels_round_trip_and_bad_files_are_named(tmp_path):
    lab = _labels()
    p = tmp_path / "gts" / "scene-0001" / "tok" / "labels.npz"
    write_labels(p, lab)
    back = read_labels(p)
    for k in ("semantics", "mask_lidar", "mask_camera"):
        assert np.array_equal(getattr(back, k), getattr(lab, k)), k
    assert back.mask_camera.dtype == bool and back.semantics.dtype == np.uint8
    with np.load(p) as z:  # the file holds what Occ3D's release holds: three uint8 arrays
        assert sorted(z.files) == ["mask_camera", "mask_lidar", "semantics"]
        assert all(z[k].dtype == np.uint8 and z[k].shape == (200, 200, 16) for k in z.files)

    def bad(**arrays):
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        return buf.getvalue()

    ok = dict(semantics=lab.semantics, mask_lidar=lab.mask_lidar.astype(np.uint8), mask_camera=lab.mask_camera.astype(np.uint8))
    cases = [({**ok, "semantics": lab.semantics[:100]},
              r"x.npz: field 'semantics' has shape \(100, 200, 16\), expected \(200, 200, 16\)"),
             ({**ok, "mask_camera": lab.mask_camera}, r"field 'mask_camera' has dtype bool, expected uint8"),
             ({**ok, "semantics": lab.semantics.astype(np.int32)}, "dtype int32, expected uint8"),
             ({k: v for k, v in ok.items() if k != "mask_lidar"}, "no array 'mask_lidar'"),
             ({**ok, "semantics": np.full(OCC3D_DIMS, 18, np.uint8)}, "holds label 18, expected 0..17"),
             ({**ok, "mask_lidar": np.full(OCC3D_DIMS, 2, np.uint8)}, "'mask_lidar' holds 2, expected 0 or 1")]
    for arrays, msg in cases:
        with pytest.raises(OccLabelError, match=msg):
            decode_labels(bad(**arrays), "x.npz")
    with pytest.raises(OccLabelError, match="x.npz: not a readable .npz"):
        decode_labels(b"not a zip", "x.npz")
    with pytest.raises(OccLabelError, match="cannot read"):
        read_labels(tmp_path / "missing.npz")
    assert decode_labels(encode_labels(lab), "y").semantics.tobytes() == lab.semantics.tobytes()


def _brute_iou(gt, pred, mask, c):
    tp = fp = fn = 0
    for g, p in zip(gt[mask].ravel(), pred[mask].ravel()):
        tp += (g == c) and (p == c)
        fp += (g != c) and (p == c)
        fn += (g == c) and (p != c)
    return tp / (tp + fp + fn)


def test_metric_perfect_shifted_and_masked():
    lab = _labels()
    gt, mask = lab.semantics, lab.mask_camera
    s = scores(confusion(gt, gt, mask))
    present = {"car", "pedestrian", "driveable_surface", "manmade"}
    assert s["miou"] == 1.0 and s["geometry_iou"] == 1.0
    assert set(s["absent_classes"]) == {"others", "barrier", "bicycle", "bus", "construction_vehicle", "motorcycle",
                                        "traffic_cone", "trailer", "truck", "other_flat", "sidewalk", "terrain",
                                        "vegetation"}
    assert all(s["iou_per_class"][c] is None for c in s["absent_classes"]) and len(present) + 13 == 17
    # a one-voxel shift along x: the exact loss of IoU per class, counted voxel by voxel
    pred = np.roll(gt, 1, axis=0)
    s = scores(confusion(gt, pred, mask))
    sub = (slice(0, 120), slice(0, 100), slice(0, 10))  # the brute-force loop on a crop holding car and pedestrian
    m2 = np.zeros_like(mask)
    m2[sub] = mask[sub]
    s_crop = scores(confusion(gt, pred, m2))
    for c, name in ((CAR, "car"), (PEDESTRIAN, "pedestrian")):
        assert s_crop["iou_per_class"][name] == pytest.approx(_brute_iou(gt[sub], pred[sub], mask[sub], c), abs=1e-12)
    want = np.mean([s["iou_per_class"][n] for n in present])
    assert s["miou"] == pytest.approx(want) and s["miou"] < 1.0
    # the challenge script's mean also averages classes that are predicted but absent from the ground truth
    pred2 = pred.copy()
    pred2[0, 0, 10] = 1  # one barrier voxel; count it only where the mask holds
    mask2 = mask.copy()
    mask2[0, 0, 10] = True
    s2 = scores(confusion(gt, pred2, mask2))
    assert s2["absent_predicted_voxels"] == {"barrier": 1}
    assert s2["miou_occ3d_script"] == pytest.approx(s2["miou"] * 4 / 5)
    # voxels outside the mask never count, whatever is predicted there
    junk = pred.copy()
    junk[~mask] = np.random.default_rng(1).integers(0, NUM_CLASSES, int((~mask).sum()))
    assert confusion(gt, junk, mask).tolist() == confusion(gt, pred, mask).tolist()
    # geometry IoU against the occupied/free counts
    go, po = (gt != FREE) & mask, (pred != FREE) & mask
    assert s["geometry_iou"] == pytest.approx((go & po).sum() / (go | po).sum())


def test_lovasz_softmax_of_hard_predictions_is_one_minus_iou():
    import torch

    rng = np.random.default_rng(0)
    labels = torch.from_numpy(rng.integers(0, 4, 300))
    pred = torch.from_numpy(rng.integers(0, 4, 300))
    probs = torch.nn.functional.one_hot(pred, 5).double()
    want = np.mean([1 - _brute_iou(labels.numpy(), pred.numpy(), np.ones(300, bool), c) for c in range(4)])
    assert float(lovasz_softmax(probs, labels)) == pytest.approx(want, abs=1e-12)
    p = torch.rand(300, 5, dtype=torch.double).softmax(-1).requires_grad_()
    lovasz_softmax(p, labels).backward()
    assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def test_bev_picture_shows_the_top_most_label_of_each_column():
    from visionpad.train.tasks.occupancy.pictures import side_by_side, top_labels

    lab = _labels()
    sem = lab.semantics.copy()
    sem[100, 90, 12] = PEDESTRIAN  # above the car
    top = top_labels(sem)
    rng = np.random.default_rng(0)
    for i, j in [(100, 90), (101, 91), (11, 11), (160, 3), (50, 50)] + [tuple(rng.integers(0, 200, 2)) for _ in range(30)]:
        col = [sem[i, j, k] for k in range(16) if sem[i, j, k] != FREE]
        assert top[i, j] == (col[-1] if col else FREE)
    assert top[100, 90] == PEDESTRIAN and top[101, 91] == CAR and top[50, 50] == DRIVEABLE_SURFACE
    img = side_by_side(sem, lab.semantics, lab.mask_camera, "t")
    assert img.ndim == 3 and img.shape[1] > 2 * 600 and img.dtype == np.uint8
