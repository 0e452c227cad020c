"""The Occ3D metric: an 18 x 18 confusion matrix over the camera-visible voxels (``mask_camera``), per-class
IoU, mIoU over the 17 non-free classes, and geometry IoU (occupied vs free).

A class that never occurs in the ground truth of the evaluated frames is *absent*: it is reported as such
and left out of ``miou``. The challenge's own script averages every class whose union is non-empty, so
an absent class that the model predicts counts there as IoU 0; that value is ``miou_occ3d_script``. On
the real val split every class occurs and the two agree.
"""

from __future__ import annotations

import numpy as np

from visionpad.occupancy.classes import FREE, NUM_CLASSES, OCC3D_CLASSES, SEMANTIC_CLASSES


def confusion(gt: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """[18, 18] int64 counts, rows ground truth, columns prediction, over the voxels where ``mask``."""
    g = gt[mask].astype(np.int64).ravel()
    p = pred[mask].astype(np.int64).ravel()
    return np.bincount(g * NUM_CLASSES + p, minlength=NUM_CLASSES ** 2).reshape(NUM_CLASSES, NUM_CLASSES)


def scores(hist: np.ndarray) -> dict:
    """Per-class IoU, mIoU (present classes), the challenge script's mIoU, geometry IoU, from a confusion matrix."""
    hist = np.asarray(hist, np.int64)
    tp = np.diag(hist)
    gt_n, pred_n = hist.sum(1), hist.sum(0)
    union = gt_n + pred_n - tp
    per_class, absent = {}, []
    for c in SEMANTIC_CLASSES:
        name = OCC3D_CLASSES[c]
        if gt_n[c] == 0:
            absent.append(name)
            per_class[name] = None
        else:
            per_class[name] = float(tp[c] / union[c])
    present = [per_class[OCC3D_CLASSES[c]] for c in SEMANTIC_CLASSES if gt_n[c] > 0]
    script = [tp[c] / union[c] for c in SEMANTIC_CLASSES if union[c] > 0]
    # geometry: occupied (any label but free) vs free
    both = hist[:FREE, :FREE].sum()
    geo_union = hist[:FREE, :].sum() + hist[:, :FREE].sum() - both
    return {
        "miou": float(np.mean(present)) if present else None,
        "miou_occ3d_script": float(np.mean(script)) if script else None,
        "iou_per_class": per_class,
        "absent_classes": absent,
        "absent_predicted_voxels": {OCC3D_CLASSES[c]: int(pred_n[c]) for c in SEMANTIC_CLASSES if gt_n[c] == 0 and pred_n[c]},
        "geometry_iou": float(both / geo_union) if geo_union > 0 else None,
        "free_iou": float(tp[FREE] / union[FREE]) if union[FREE] > 0 else None,
        "voxels_scored": int(hist.sum()),
        "gt_voxels_per_class": {OCC3D_CLASSES[c]: int(gt_n[c]) for c in range(NUM_CLASSES)},
    }


def weighted_scores(frames: list, weights: np.ndarray) -> dict:
    """:func:`scores` of the frames' confusion matrices (``frame_records``) summed with integer ``weights`` [F] (how
    often each frame is drawn: the data-efficiency experiment's bootstrap over val frames)."""
    hist = np.tensordot(np.asarray(weights, np.int64), np.asarray(frames, np.int64), axes=1)
    return scores(hist)


class OccupancyMetric:
    """Accumulates the confusion matrix frame by frame, and keeps each frame's (``frame_records``)."""

    def __init__(self):
        self.hist = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
        self.frames = 0
        self.per_frame: list = []

    def add(self, gt: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> None:
        c = confusion(gt, pred, mask)
        self.hist += c
        self.per_frame.append(c.tolist())
        self.frames += 1

    def result(self) -> dict:
        return {"frames": self.frames, **scores(self.hist), "frame_records": self.per_frame}
