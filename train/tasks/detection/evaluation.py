"""``visionpad evaluate --task detection``: predictions on every key frame of a split -> the official
submission JSON (global frame) -> the devkit's ``DetectionEval`` with ``detection_cvpr_2019`` against the
dataroot the shards were made from (NDS, mAP, TP errors, per-class AP), once as the devkit defines it
and once with every class range clipped to what the model's grid can see. Plus pictures.
"""

from __future__ import annotations

import contextlib
import io
import logging
from pathlib import Path

import numpy as np

from visionpad.detection.class_map import read_class_map
from visionpad.detection.classes import DETECTION_CLASSES
from visionpad.detection.frame_ap import frame_records
from visionpad.detection.submission import SubmissionError, boxes_to_global, check_submission, make_submission
from visionpad.io_utils import atomic_write_json
from visionpad.shards.splits import ALL_SCENES, SPLITS_OF_VERSION, registered_parent, resolve_split

from .pictures import bev_picture, camera_picture, gt_as_detections
from ..evaluation import Scorer

logger = logging.getLogger(__name__)
TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")


def grid_reach_m(cfg) -> float:
    """Largest distance from the ego at which every direction is inside the grid (its inscribed circle)."""
    return float(min(min(-a, b) for a, b in zip(cfg.grid_min[:2], cfg.grid_max[:2])))


class DetectionScorer(Scorer):
    """Predictions of every key frame as submission records (global frame); the devkit scores them at the end."""

    def __init__(self, model, cfg, ds, split, dataroot=None):
        super().__init__(model, cfg, ds, split, dataroot)
        self.results = {}

    def add(self, batch):
        self.det = self.model.det_head.decode(self.model(batch))[0]
        tok = batch["sample_token"][0]
        T_global_ref = batch["T_global_ego"][0, 0].numpy().astype(np.float64)
        self.results[tok] = boxes_to_global(self.det, T_global_ref, tok)

    def picture(self, batch, folder):
        det, cfg, tok = self.det, self.cfg, batch["sample_token"][0]
        gt = gt_as_detections(batch["boxes"][0])
        bev = bev_picture(gt, det, cfg.grid_min, cfg.grid_max, title=f"{batch['scene_name'][0]} {tok[:8]}: "
                          "GT thin, predictions thick")
        img, channel = self.first_camera(batch)
        # the first camera's own ego pose is the reference frame, so its T_ref_cam is its T_ego_cam
        cam = camera_picture(img, batch["K"][0, 0].numpy(), batch["T_ego_cam"][0, 0].numpy(), det, channel, gt)
        self.write_pictures(batch, folder, bev, cam)

    def finish(self, out_dir, max_samples):
        """OUT/results_nusc.json, then the devkit's scores as defined and clipped to the grid's reach (not for a
        partial submission, which the devkit refuses)."""
        from nuscenes.nuscenes import NuScenes

        result_path = out_dir / "results_nusc.json"
        atomic_write_json(result_path, make_submission(self.results), indent=None)
        res = {"samples": len(self.results), "results_json": str(result_path), "grid_reach_m": grid_reach_m(self.cfg)}
        if max_samples:
            logger.warning("--max-samples: the submission covers %d samples, not the whole split; devkit not run",
                           len(self.results))
            return res
        source, split = self.ds.src.index.source_of(self.ds.scene_names, "detection evaluation"), self.split
        root = source.local_dataroot(self.dataroot)
        if root is None:
            where = f" (recorded as {source.dataroot})" if source.dataroot else ""
            raise ValueError(f"the dataroot the shards were prepared from{where} is not known on this machine: pass "
                             "--dataroot with your copy of it (the devkit scores against its tables)")
        nusc = NuScenes(source.version, root, verbose=False)
        class_map = read_class_map(self.cfg.class_map) if self.cfg.class_map else None
        res["official"] = score_submission(nusc, result_path, split, out_dir / "devkit", class_map=class_map)
        res["clipped"] = score_submission(nusc, result_path, split, out_dir / "devkit_clipped", grid_reach_m(self.cfg),
                                          class_map)
        return res

    def logged(self, res):
        if "official" not in res:
            return None
        return {k: {m: res[k][m] for m in ("nds", "map", "tp_errors")} for k in ("official", "clipped")}


def split_sample_tokens(nusc, split: str) -> list[str]:
    """The sample tokens of ``split`` (``all``: every sample of the tables)."""
    names = resolve_split(split, nusc.dataroot, nusc.version)
    scene_name = {s["token"]: s["name"] for s in nusc.scene}
    return [s["token"] for s in nusc.sample if names is None or scene_name[s["scene_token"]] in names]


class _SplitPart:
    """The devkit's NuScenes with only some samples listed: ``DetectionEval`` scores the samples of its ``eval_set``
    that its ``nusc.sample`` lists, so a registered part of a devkit split (a run's held-out train scenes) is scored
    by the devkit itself under the parent split's name. Everything else is the wrapped object's."""

    def __init__(self, nusc, sample_tokens):
        keep = set(sample_tokens)
        self._nusc = nusc
        self.sample = [s for s in nusc.sample if s["token"] in keep]

    def __getattr__(self, name):
        return getattr(self._nusc, name)


class _MappedTables:
    """The devkit's NuScenes whose annotations read as the nuScenes category of their mapped class
    (``class_map.devkit_category``), with only the attributes the devkit knows, and whose ``box_velocity`` survives
    links out of the tables (``prep.scan.box_velocity``): the devkit's own ground-truth loader then scores a rig's
    own categories. Everything else is the wrapped object's."""

    def __init__(self, nusc, class_map):
        from nuscenes.eval.detection.constants import ATTRIBUTE_NAMES

        from visionpad.detection.class_map import devkit_category

        self._nusc, self._map, self._cat = nusc, class_map, devkit_category
        self._known = {a["token"] for a in nusc.attribute if a["name"] in ATTRIBUTE_NAMES}

    def get(self, table, token):
        rec = self._nusc.get(table, token)
        if table != "sample_annotation":
            return rec
        return {**rec, "category_name": self._cat(rec["category_name"], self._map),
                "attribute_tokens": [t for t in rec["attribute_tokens"] if t in self._known][:1]}

    def box_velocity(self, token, max_time_diff: float = 1.5):
        from ....prep.scan import box_velocity

        return box_velocity(self._nusc, token)

    def __getattr__(self, name):
        return getattr(self._nusc, name)


def detection_eval_of(nusc, config, result_path: str, sample_tokens, output_dir: str):
    """The devkit's DetectionEval on given sample tokens: its own prediction and ground-truth loaders
    (``load_prediction_of_sample_tokens``, ``load_gt_of_sample_tokens``, as its ``__init__`` uses them for a custom
    split), its centre-distance and range filters, then its ``evaluate`` / ``main``; only the samples come from
    here, for a version the devkit has no splits for (Lyft's ``v1.01-train`` with its own splits.json) or a class
    map. (Its ``__init__`` takes a split name and looks it up in the devkit's nuScenes splits first.)"""
    import os

    from nuscenes.eval.common.loaders import (add_center_dist, filter_eval_boxes, load_gt_of_sample_tokens,
                                              load_prediction_of_sample_tokens)
    from nuscenes.eval.detection.data_classes import DetectionBox
    from nuscenes.eval.detection.evaluate import DetectionEval

    ev = DetectionEval.__new__(DetectionEval)
    ev.nusc, ev.result_path, ev.eval_set, ev.output_dir, ev.verbose, ev.cfg = \
        nusc, result_path, "sample tokens", output_dir, False, config
    ev.plot_dir = os.path.join(output_dir, "plots")
    os.makedirs(ev.plot_dir, exist_ok=True)
    ev.pred_boxes, ev.meta = load_prediction_of_sample_tokens(result_path, config.max_boxes_per_sample, DetectionBox,
                                                              sample_tokens=sample_tokens)
    ev.gt_boxes = load_gt_of_sample_tokens(nusc, sample_tokens, DetectionBox)
    ev.pred_boxes = filter_eval_boxes(nusc, add_center_dist(nusc, ev.pred_boxes), config.class_range)
    ev.gt_boxes = filter_eval_boxes(nusc, add_center_dist(nusc, ev.gt_boxes), config.class_range)
    ev.sample_tokens = ev.gt_boxes.sample_tokens
    return ev


def devkit_metrics(nusc, result_path: Path, split: str, out_dir: Path, clip_range_m: float | None = None,
                   class_map: dict | None = None) -> dict:
    """DetectionEval(detection_cvpr_2019) -> its metrics summary, plus the GT box count per class it scored.
    ``clip_range_m`` caps every class range (the devkit's own filter then drops farther boxes). A registered split
    (``shards.splits.registered_split``) is scored as the part of its devkit split it is (:class:`_SplitPart`); a
    version the devkit has no splits for, or a ``class_map``, through :func:`detection_eval_of`."""
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.data_classes import DetectionConfig
    from nuscenes.eval.detection.evaluate import DetectionEval

    dc = config_factory("detection_cvpr_2019")
    if clip_range_m is not None:
        d = dc.serialize()
        d["class_range"] = {k: min(v, clip_range_m) for k, v in d["class_range"].items()}
        dc = DetectionConfig.deserialize(d)
    # the devkit's own split names are its eval sets; any other (a class map, another version, every scene) is
    # scored through its loaders on the split's sample tokens
    own = class_map is not None or nusc.version not in SPLITS_OF_VERSION or split == ALL_SCENES
    parent = registered_parent(split)
    if parent is not None and not own:
        nusc, split = _SplitPart(nusc, split_sample_tokens(nusc, split)), parent
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        if own:
            ev = detection_eval_of(_MappedTables(nusc, class_map), dc, str(result_path),
                                   split_sample_tokens(nusc, split), str(out_dir))
        else:
            ev = DetectionEval(nusc, dc, str(result_path), split, str(out_dir), verbose=False)
        summary = ev.main(plot_examples=0, render_curves=False)
    counts = {c: 0 for c in DETECTION_CLASSES}
    for b in ev.gt_boxes.all:
        counts[b.detection_name] += 1
    n_pred = len(ev.pred_boxes.all)
    # the devkit's matching per frame: the data-efficiency experiment's bootstrap over val frames re-scores mAP
    frames = frame_records(ev.gt_boxes, ev.pred_boxes, list(dc.class_names), list(dc.dist_ths))
    return {"nds": summary["nd_score"], "map": summary["mean_ap"],
            "tp_errors": {k: summary["tp_errors"][k] for k in TP_METRICS},
            "ap_per_class": summary["mean_dist_aps"], "tp_errors_per_class": summary["label_tp_errors"],
            "gt_boxes_per_class": counts,
            "classes_present": [c for c in DETECTION_CLASSES if counts[c]], "predictions_scored": n_pred,
            "class_range_m": dc.class_range, "frame_records": frames}


def empty_metrics() -> dict:
    return {"nds": 0.0, "map": 0.0, "tp_errors": {k: 1.0 for k in TP_METRICS},
            "ap_per_class": {c: 0.0 for c in DETECTION_CLASSES}, "predictions_scored": 0,
            "note": "no predictions at all: NDS and mAP are 0 (the devkit raises on an empty submission)"}


def score_submission(nusc, result_path: Path, split: str, out_dir: Path, clip_range_m: float | None = None,
                     class_map: dict | None = None) -> dict:
    """Check a submission file against the split (every sample present, valid names and values) and score
    it with the devkit; an empty submission scores 0 with a warning."""
    import json

    try:
        sub = json.loads(Path(result_path).read_text())
    except (OSError, ValueError) as e:
        raise SubmissionError(f"{result_path}: not a readable submission JSON ({e})") from None
    check_submission(sub, split_sample_tokens(nusc, split), where=str(result_path))
    if not any(sub["results"].values()):
        logger.warning("%s: no predictions at all for %s: NDS and mAP are 0", result_path, split)
        return empty_metrics()
    return devkit_metrics(nusc, result_path, split, out_dir, clip_range_m, class_map)


def format_detection(res: dict) -> str:
    lines = [f"samples {res['samples']}  split {res['split']}  submission {res['results_json']}"]
    for key, label in (("official", "detection_cvpr_2019"),
                       ("clipped", f"class ranges clipped to the grid's {res['grid_reach_m']:.0f} m")):
        if key not in res:
            continue
        m = res[key]
        lines.append(f"{label}: NDS {m['nds']:.4f}  mAP {m['map']:.4f}  " +
                     "  ".join(f"m{k.split('_')[0][:5].upper()} {m['tp_errors'][k]:.3f}" for k in TP_METRICS))
        if "gt_boxes_per_class" in m:
            lines.append("  AP per class (GT boxes): " + ", ".join(
                f"{c} {m['ap_per_class'][c]:.3f} ({m['gt_boxes_per_class'][c]})" for c in DETECTION_CLASSES))
            absent = [c for c in DETECTION_CLASSES if c not in m["classes_present"]]
            if absent:
                lines.append(f"  absent from the ground truth (AP 0 by the devkit's rule): {', '.join(absent)}")
    return "\n".join(lines)
