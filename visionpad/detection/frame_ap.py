"""The devkit's mAP (``nuscenes.eval.detection.algo.accumulate`` + ``calc_ap``) recomputed for any weighting of the
scored key frames, for the data-efficiency experiment's bootstrap over val frames.

The devkit matches each prediction to the closest free ground-truth box of its own sample, in order of decreasing
confidence; which ground truth is free depends only on the predictions of the same sample, so whether a prediction
is a true positive at a distance threshold is a property of its frame alone. That flag, the prediction's score and
each frame's ground-truth count per class are the frame's record (:func:`frame_records`). A multiset of frames
(weights = how often each is drawn) then scores as the devkit would score the frames duplicated: the predictions
in the devkit's confidence order, true and false positives summed with their frame's weight, precision against
recall interpolated at 101 points, the low recalls and precisions clipped (:func:`weighted_map`). With every
weight 1 this is the devkit's mean AP (tested against ``DetectionEval`` itself). The devkit has no entry point for
weighted frames, hence this module.
"""

from __future__ import annotations

import numpy as np

# the devkit's precision-recall sampling: 101 recall points (DetectionMetricData.nelem)
RECALL_POINTS = 101


def _devkit_order(scores: list[float]) -> list[int]:
    """Indices by decreasing confidence, ties by decreasing index: ``accumulate``'s ``sorted(...)[::-1]``."""
    return [i for (_, i) in sorted((v, i) for (i, v) in enumerate(scores))][::-1]


def frame_records(gt_boxes, pred_boxes, class_names, dist_ths) -> dict:
    """Per class, the devkit's matching as frame records, from its filtered EvalBoxes (``ev.gt_boxes``,
    ``ev.pred_boxes``): {"tokens": [F] sample tokens, "dist_ths": [T], "classes": {name: {"npos": [F] ground-truth
    boxes per frame, "frame": [N] frame index, "tp": [N][T] 0/1}}} with the N predictions in the devkit's order."""
    tokens = list(gt_boxes.sample_tokens)
    index = {t: i for i, t in enumerate(tokens)}
    out = {"tokens": tokens, "dist_ths": [float(d) for d in dist_ths], "classes": {}}
    for name in class_names:
        npos = [sum(1 for b in gt_boxes[t] if b.detection_name == name) for t in tokens]
        preds = [b for b in pred_boxes.all if b.detection_name == name]
        order = _devkit_order([b.detection_score for b in preds])
        tp = np.zeros((len(preds), len(dist_ths)), np.int8)
        for j, th in enumerate(dist_ths):
            taken = set()
            for rank, i in enumerate(order):
                p = preds[i]
                best, match = np.inf, None
                for g_idx, g in enumerate(gt_boxes[p.sample_token]):
                    if g.detection_name == name and (p.sample_token, g_idx) not in taken:
                        d = float(np.linalg.norm(np.array(g.translation[:2]) - np.array(p.translation[:2])))
                        if d < best:
                            best, match = d, g_idx
                if best < th:
                    taken.add((p.sample_token, match))
                    tp[rank, j] = 1
        out["classes"][name] = {"npos": npos, "frame": [index[preds[i].sample_token] for i in order],
                                "tp": tp.tolist()}
    return out


def _ap(tp_w: np.ndarray, fp_w: np.ndarray, npos: float, min_recall: float, min_precision: float) -> float:
    """calc_ap of one class and threshold from the weighted true / false positives in confidence order."""
    if npos <= 0 or tp_w.sum() == 0:  # the devkit's no_predictions(): precision 0 everywhere
        return 0.0
    tp, fp = np.cumsum(tp_w), np.cumsum(fp_w)
    keep = (tp + fp) > 0  # a prediction of a frame drawn 0 times adds nothing
    prec, rec = tp[keep] / (tp[keep] + fp[keep]), tp[keep] / npos
    p = np.interp(np.linspace(0, 1, RECALL_POINTS), rec, prec, right=0)
    p = p[round(100 * min_recall) + 1:] - min_precision
    p[p < 0] = 0
    return float(np.mean(p)) / (1.0 - min_precision)


def weighted_map(records: dict, weights: np.ndarray,  # [F] how often each frame counts
                 min_recall: float = 0.1, min_precision: float = 0.1) -> float:
    """The devkit's mean AP (over every class and distance threshold) of the frames weighted by ``weights``;
    ``min_recall`` / ``min_precision``: detection_cvpr_2019's 0.1 / 0.1."""
    w = np.asarray(weights, np.float64)
    aps = []
    for rec in records["classes"].values():
        npos = float(np.dot(np.asarray(rec["npos"], np.float64), w))
        fw = w[np.asarray(rec["frame"], np.int64)] if rec["frame"] else np.zeros(0)
        tp = np.asarray(rec["tp"], np.float64).reshape(len(fw), len(records["dist_ths"]))
        for j in range(len(records["dist_ths"])):
            aps.append(_ap(fw * tp[:, j], fw * (1 - tp[:, j]), npos, min_recall, min_precision))
    return float(np.mean(aps)) if aps else 0.0
