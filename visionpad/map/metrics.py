"""The two public map-segmentation protocols, accumulated over a split.

* BEVFusion (mit-han-lab/bevfusion, ``NuScenesDataset.evaluate_map``): per class and threshold t in 0.35, 0.40, ...,
  0.65, a cell is predicted when its probability is >= t; true/false positives and false negatives are summed over
  every cell of every sample; IoU = TP / (TP + FP + FN); a class scores the maximum over the thresholds and the
  headline is the mean over the classes.
* UniAD (OpenDriveLab/UniAD, its panoptic map head's evaluation): masks predicted at probability > 0.5;
  ``lanes`` = the union of the thing classes (divider, ped_crossing_edge, contour) against the union of their
  ground truth (after UniAD's overlap filter), ``drivable`` the stuff class; intersections and unions summed over
  the split, IoU = sum of intersections / sum of unions. The thing classes are reported one by one too.

A class with no ground-truth cell over the split is *absent*: reported as such (``None``) and left out of the mean;
``miou_bevfusion_script`` is the mean the public script prints, which counts an absent class as its IoU (0 when it
was predicted anywhere, else 0 as well, from its 1e-7 guard).
"""

from __future__ import annotations

import numpy as np

from visionpad.map.classes import BEVFUSION_CLASSES, UNIAD_THINGS

BEVFUSION_THRESHOLDS = (0.35, 0.40, 0.45, 0.50, 0.55, 0.60, 0.65)
UNIAD_THRESHOLD = 0.5


class BevfusionIoU:
    def __init__(self, classes=BEVFUSION_CLASSES, thresholds=BEVFUSION_THRESHOLDS):
        self.classes, self.thresholds = tuple(classes), np.asarray(thresholds, np.float64)
        K, T = len(self.classes), len(self.thresholds)
        self.tp, self.fp, self.fn = (np.zeros((K, T), np.int64) for _ in range(3))
        self.gt_cells = np.zeros(K, np.int64)
        self.frames = 0
        self.per_frame: list = []  # each frame's [4, K, T] (tp, fp, fn, gt cells broadcast over T)

    def add(self, prob: np.ndarray,   # [K, X, Y] probabilities of ``classes``
            gt: np.ndarray,           # [K, X, Y] bool
            valid: np.ndarray | None = None) -> None:  # [X, Y] bool: the cells scored (None = all)
        K = len(self.classes)
        before = [a.copy() for a in (self.tp, self.fp, self.fn)] + [np.repeat(self.gt_cells[:, None],
                                                                               len(self.thresholds), 1)]
        sel = np.ones(prob.shape[1:], bool) if valid is None else valid
        p = prob.reshape(K, -1)[:, sel.reshape(-1)]
        g = gt.reshape(K, -1)[:, sel.reshape(-1)].astype(bool)
        for k in range(K):
            # cells sorted by probability: the predicted set of threshold t is a suffix, so counts are searchsorted
            order = np.argsort(p[k], kind="stable")
            ps, gs = p[k][order], g[k][order]
            pos_after = np.concatenate([np.cumsum(gs[::-1])[::-1], [0]])   # GT positives at index >= i
            first = np.searchsorted(ps, self.thresholds, side="left")      # first index with p >= t
            n_pred = len(ps) - first
            tp = pos_after[first]
            self.tp[k] += tp
            self.fp[k] += n_pred - tp
            self.fn[k] += int(gs.sum()) - tp
            self.gt_cells[k] += int(gs.sum())
        after = (self.tp, self.fp, self.fn, np.repeat(self.gt_cells[:, None], len(self.thresholds), 1))
        self.per_frame.append([(a - b).tolist() for a, b in zip(after, before)])
        self.frames += 1

    def result(self) -> dict:
        return {**self.scores(self.tp, self.fp, self.fn, self.gt_cells), "frames": self.frames,
                "frame_records": self.per_frame}

    def weighted(self, frames: list, weights: np.ndarray) -> dict:
        """:meth:`result`'s scores of the frames' counts (``frame_records``) summed with integer ``weights`` [F]."""
        tp, fp, fn, gt = np.tensordot(np.asarray(weights, np.int64), np.asarray(frames, np.int64), axes=1)
        return self.scores(tp, fp, fn, gt[:, 0])

    def scores(self, tp, fp, fn, gt_cells) -> dict:
        union = tp + fp + fn
        iou = np.where(union > 0, tp / np.maximum(union, 1), 0.0)
        per_class, absent = {}, []
        for k, name in enumerate(self.classes):
            if gt_cells[k] == 0:
                absent.append(name)
                per_class[name] = None
                continue
            per_class[name] = {"iou_max": float(iou[k].max()), "best_threshold": float(self.thresholds[iou[k].argmax()]),
                               "iou_at": {f"{t:.2f}": float(v) for t, v in zip(self.thresholds, iou[k])}}
        present = [v["iou_max"] for v in per_class.values() if v is not None]
        return {"miou": float(np.mean(present)) if present else None,
                "miou_bevfusion_script": float(iou.max(1).mean()) if len(self.classes) else None,
                "iou_per_class": {n: (None if v is None else v["iou_max"]) for n, v in per_class.items()},
                "per_class": per_class, "absent_classes": absent,
                "gt_cells_per_class": {n: int(c) for n, c in zip(self.classes, gt_cells)},
                "thresholds": [float(t) for t in self.thresholds]}


class UniadIoU:
    KEYS = ("lanes", "drivable") + UNIAD_THINGS

    def __init__(self, threshold: float = UNIAD_THRESHOLD):
        self.threshold = threshold
        self.inter = dict.fromkeys(self.KEYS, 0)
        self.union = dict.fromkeys(self.KEYS, 0)
        self.gt_cells = dict.fromkeys(self.KEYS, 0)
        self.frames = 0
        self.per_frame: list = []  # each frame's [3, keys] (intersection, union, gt cells)

    def add(self, things_prob: np.ndarray,    # [3, X, Y] UNIAD_THINGS probabilities
            drivable_prob: np.ndarray,        # [X, Y]
            things_gt: np.ndarray,            # [3, X, Y] after the overlap filter
            drivable_gt: np.ndarray,          # [X, Y]
            valid: np.ndarray | None = None) -> None:
        sel = np.ones(drivable_prob.shape, bool) if valid is None else valid
        pt, gt = things_prob > self.threshold, things_gt.astype(bool)
        pairs = {"lanes": (pt.any(0), gt.any(0)), "drivable": (drivable_prob > self.threshold, drivable_gt.astype(bool)),
                 **{n: (pt[i], gt[i]) for i, n in enumerate(UNIAD_THINGS)}}
        frame = [[0] * len(self.KEYS) for _ in range(3)]
        for i, (k, (p, g)) in enumerate(pairs.items()):
            p, g = p & sel, g & sel
            frame[0][self.KEYS.index(k)] = n_inter = int((p & g).sum())
            frame[1][self.KEYS.index(k)] = n_union = int((p | g).sum())
            frame[2][self.KEYS.index(k)] = n_gt = int(g.sum())
            self.inter[k] += n_inter
            self.union[k] += n_union
            self.gt_cells[k] += n_gt
        self.per_frame.append(frame)
        self.frames += 1

    def result(self) -> dict:
        return {"frames": self.frames, **self.scores(self.inter, self.union, self.gt_cells),
                "frame_records": self.per_frame}

    def weighted(self, frames: list, weights: np.ndarray) -> dict:
        """:meth:`result`'s scores of the frames' counts (``frame_records``) summed with integer ``weights`` [F]."""
        inter, union, gt = np.tensordot(np.asarray(weights, np.int64), np.asarray(frames, np.int64), axes=1)
        return self.scores(*({k: int(a[i]) for i, k in enumerate(self.KEYS)} for a in (inter, union, gt)))

    def scores(self, inter: dict, union: dict, gt_cells: dict) -> dict:
        iou = {k: (None if gt_cells[k] == 0 else inter[k] / max(union[k], 1)) for k in self.KEYS}
        return {"threshold": self.threshold, "iou": iou, "absent_classes": [k for k in self.KEYS if gt_cells[k] == 0],
                "intersection": dict(inter), "union": dict(union), "gt_cells": dict(gt_cells)}
