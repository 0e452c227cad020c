"""Map segmentation fine-tuning: the encoder + the BEV map head (``visionpad.map.head``), trained on the map layers of
the labelled key frames rasterised on the canvas (``datasets.fields.MapLayers``); loss ``visionpad.map.loss``."""

from __future__ import annotations

from visionpad.map.canvas import parse_canvas

from ....datasets import MapLayers
from ..base import FinetuneTask, Validator
from .evaluation import MapScorer, format_map

MAP_CLASS_COLUMNS = ("drivable_area", "ped_crossing", "walkway", "stop_line", "divider")


def map_field(cfg) -> MapLayers:
    return MapLayers(parse_canvas(cfg.map_canvas), tuple(cfg.grid_min), tuple(cfg.grid_max), cfg.map_masks)


def map_model(cfg):
    from visionpad.map.model import MapModel

    from ...build import encoder_spec

    return MapModel(encoder_spec(cfg), parse_canvas(cfg.map_canvas), cfg.map_hidden)


class MapTask(FinetuneTask):
    name = "map"
    summary = "BEV map segmentation of the map expansion's layers, scored by BEVFusion's and UniAD's protocols"
    progress_keys = ("total", "focal")
    # BEVFusion's mIoU over the canvas cells inside the model's grid
    validator = Validator("val_miou_grid", True, None)
    scorer = MapScorer
    format_result = staticmethod(format_map)
    title, tag = "BEV map segmentation (nuScenes map expansion)", "map"
    result_keys = (("model_grid", "canvas cells inside the model's grid (it cannot see farther)"),
             ("whole_canvas", "the whole canvas (outside the model's grid nothing is predicted)"))
    headline = ("mIoU", "lanes_IoU")
    converged_tol = 0.01

    @classmethod
    def model(cls, cfg):
        return map_model(cfg)

    @classmethod
    def dataset_fields(cls, cfg):
        return (map_field(cfg),)

    def losses(self, net, batch):
        from visionpad.map.loss import map_losses

        o = net(batch)
        m = batch["map"]
        return map_losses(o["map_logits"], m["masks"], m["in_grid"], self.cfg.map_focal_gamma, self.cfg.w_map), o

    def preview(self, path, batch, outputs):
        from .pictures import write_training_preview

        write_training_preview(path, batch, outputs, parse_canvas(self.cfg.map_canvas))

    @classmethod
    def validation_scores(cls, checkpoint, shards, split, max_samples, out_dir):
        r = cls.evaluate(checkpoint, shards, split, out_dir, max_samples, pictures=0)
        return {"val_miou_grid": r["model_grid"]["bevfusion"]["miou"],
                "val_lanes_iou_grid": r["model_grid"]["uniad"]["iou"]["lanes"],
                "val_miou": r["whole_canvas"]["bevfusion"]["miou"]}

    @staticmethod
    def frames_of(m):
        return len(m["bevfusion"].get("frame_records", []))

    @staticmethod
    def resampled(m, weights):
        from visionpad.map.metrics import BevfusionIoU, UniadIoU

        b, u = m["bevfusion"], m["uniad"]
        if "frame_records" not in b or "frame_records" not in u:
            return {}
        return {"mIoU": BevfusionIoU().weighted(b["frame_records"], weights)["miou"],
                "lanes_IoU": UniadIoU().weighted(u["frame_records"], weights)["iou"]["lanes"]}

    @staticmethod
    def table_columns(m):
        b, u = m["bevfusion"], m["uniad"]["iou"]
        return {"mIoU": b["miou"], "lanes_IoU": u["lanes"], "drivable_IoU_uniad": u["drivable"],
                **{c: b["iou_per_class"][c] for c in MAP_CLASS_COLUMNS}}


# the evaluation of ``visionpad evaluate --task map`` (``FinetuneTask.evaluate``)
evaluate_map = MapTask.evaluate
