"""Detection fine-tuning: the encoder + a BEV CenterPoint head (``visionpad.detection.head``), targets from the boxes
of the labelled key frames (``visionpad.detection.targets``); scored with the devkit's DetectionEval."""

from __future__ import annotations

from ....datasets import Boxes
from ..base import FinetuneTask, Validator
from .evaluation import DetectionScorer, format_detection

TP_COLUMNS = (("mATE", "trans_err"), ("mASE", "scale_err"), ("mAOE", "orient_err"), ("mAVE", "vel_err"),
              ("mAAE", "attr_err"))


def detector(cfg):
    from visionpad.detection.model import Detector

    from ...build import encoder_spec

    return Detector(encoder_spec(cfg), cfg.det_hidden, cfg.det_top_k, cfg.w_det_heatmap, cfg.w_det_reg)


class DetectionTask(FinetuneTask):
    name = "detection"
    summary = "3D boxes of the ten nuScenes classes, scored by the devkit's DetectionEval (NDS, mAP)"
    progress_keys = ("total", "heatmap", "reg")
    fields = (Boxes(),)
    # the devkit's NDS with class ranges clipped to the grid's reach (the model cannot see farther)
    validator = Validator("val_nds_clipped", True, None)
    scorer = DetectionScorer
    format_result = staticmethod(format_detection)
    title, tag = "detection", "det"
    result_keys = (("clipped", "class ranges clipped to the grid's reach (the model cannot see farther)"),
             ("official", "detection_cvpr_2019 as defined (ranges up to 50 m)"))
    headline = ("NDS", "mAP")
    converged_tol = 0.02
    class_table = "ap_per_class"

    @classmethod
    def model(cls, cfg):
        return detector(cfg)

    @classmethod
    def dataset_fields(cls, cfg):
        """The boxes, renamed by the run's ``class_map`` when it has one."""
        if not cfg.class_map:
            return cls.fields
        from visionpad.detection.class_map import read_class_map

        return (Boxes(tuple(sorted(read_class_map(cfg.class_map).items()))),)

    @classmethod
    def evaluation_errors(cls):
        from visionpad.detection.class_map import ClassMapError
        from visionpad.detection.submission import SubmissionError

        return (SubmissionError, ClassMapError)

    def losses(self, net, batch):
        from visionpad.detection.targets import batch_targets

        cfg = self.cfg
        o = net(batch)
        t = batch_targets(batch["boxes"], cfg.grid_min, cfg.grid_max, cfg.grid_dims, cfg.det_min_overlap,
                          cfg.det_min_radius, device=o["heatmap"].device)
        return self.model.det_head.losses(o, t), o

    def preview(self, path, batch, outputs):
        from .pictures import write_training_preview

        write_training_preview(path, batch, outputs, self.model.det_head, self.cfg)

    @classmethod
    def validation_scores(cls, checkpoint, shards, split, max_samples, out_dir):
        r = cls.evaluate(checkpoint, shards, split, out_dir, max_samples, pictures=0)
        return {"val_nds_clipped": r["clipped"]["nds"], "val_map_clipped": r["clipped"]["map"],
                "val_nds": r["official"]["nds"], "val_map": r["official"]["map"]}

    @staticmethod
    def frames_of(m):
        return len(m.get("frame_records", {}).get("tokens", []))

    @staticmethod
    def resampled(m, weights):
        """mAP re-scored (``visionpad.detection.frame_ap``); NDS's TP errors are not, so it is bootstrapped over seeds."""
        from visionpad.detection.frame_ap import weighted_map

        return {"mAP": weighted_map(m["frame_records"], weights)} if "frame_records" in m else {}

    @staticmethod
    def table_columns(m):
        return {"NDS": m["nds"], "mAP": m["map"], **{name: m["tp_errors"][k] for name, k in TP_COLUMNS
                                                    if k in m["tp_errors"]}}


# the evaluation of ``visionpad evaluate --task detection`` (``FinetuneTask.evaluate``)
evaluate_detection = DetectionTask.evaluate
