"""The data-efficiency experiment: its summary and verdicts, and one tiny end-to-end run."""

import json

import pytest

from visionpad.train.data_efficiency import ExperimentOptions, run_experiment, summarise, table, verdicts


def _res(nds):  # {(fraction, init): [nds per seed]}
    runs = []
    for (f, init), vals in nds.items():
        for s, v in enumerate(vals):
            m = {"nds": v, "map": v / 2, "tp_errors": {"trans_err": 0.5, "scale_err": 0.3, "orient_err": 0.7,
                                                        "vel_err": 0.9, "attr_err": 0.4}}
            runs.append({"fraction": f, "init": init, "seed": s, "clipped": m, "official": m})
    return {"runs": runs}


def test_summary_and_verdicts():
    res = _res({(0.1, "pretrained"): [0.30, 0.32, 0.34], (0.1, "scratch"): [0.10, 0.12, 0.14],
                (1.0, "pretrained"): [0.40, 0.50, 0.45], (1.0, "scratch"): [0.44, 0.46, 0.48]})
    s = summarise(res)
    assert s[(0.1, "pretrained")]["NDS"][0] == pytest.approx(0.32) and s[(0.1, "pretrained")]["NDS"][2] == 3
    assert s[(0.1, "scratch")]["mAP"][0] == pytest.approx(0.06)
    v = verdicts(res)
    assert "**helps**" in v[0] and "**no separable difference**" in v[1]
    assert "**hurts**" in verdicts(_res({(0.5, "pretrained"): [0.1, 0.1], (0.5, "scratch"): [0.3, 0.3]}))[0]
    assert "no verdict" in verdicts(_res({(0.5, "pretrained"): [0.4], (0.5, "scratch"): [0.1]}))[0]
    assert "0.1600 vs scratch 0.0600 mAP" in verdicts(res, "clipped", "mAP")[0]
    t = table(res, "clipped")
    assert len(t) == 2 + 4 and t[2].startswith("| 0.1 | gs (VisionPAD pre-training) | 0.3200 ± 0.0163 | 0.1600 ± "
                                               "0.0082 | 0.5000")
    assert "mAVE" in t[0] and t[2].count("±") == 7


def test_a_run_has_converged_when_its_tail_is_flat():
    from visionpad.train.data_efficiency import flattened

    curve = [(100, 0.1), (200, 0.2), (300, 0.25), (400, 0.251), (500, 0.255)]
    assert flattened(curve, 500, 0.02)           # steps >= 400: 0.251, 0.255
    assert not flattened(curve, 500, 0.003)
    assert not flattened(curve[:4], 500, 0.02)    # one validation in the last 20 %: not enough to tell
    assert not flattened([(100, 0.1), (400, 0.1), (500, 0.3)], 500, 0.02)


def test_three_arms_name_each_comparison():
    res = _res({(0.5, "pretrained"): [0.40, 0.42], (0.5, "volume"): [0.20, 0.22], (0.5, "scratch"): [0.30, 0.31]})
    v = verdicts(res)
    assert len(v) == 3
    assert v[0].startswith("- 0.5 of the labels: gs (VisionPAD pre-training)") and "**helps**" in v[0]
    assert "volume (UniPAD-style pre-training)" in v[1] and "**hurts**" in v[1]
    assert "**gs is better**" in v[2]
    t = table(res)
    assert [line.split(" | ")[1] for line in t[2:]] == ["gs (VisionPAD pre-training)",
                                                         "volume (UniPAD-style pre-training)", "scratch"]


@pytest.mark.slow
def test_tiny_experiment_end_to_end(tmp_path):
    opt = ExperimentOptions(out=str(tmp_path / "de"), scenes=5, seconds=1.5, width=64, height=36, pretrain_steps=2,
                            fractions=(0.5, 1.0), seeds=(0,), epochs=1, arms=("gs", "volume", "scratch"))
    res = run_experiment(opt)
    assert len(res["runs"]) == 6 and {r["init"] for r in res["runs"]} == {"pretrained", "volume", "scratch"}
    assert (tmp_path / "de" / "pretrain_volume" / "checkpoints" / "last.pt").exists()
    assert set(res["depth"]) == {"pretrained", "untrained", "pretrained_volume", "untrained_volume"}
    for r in res["runs"]:
        assert 0 <= r["clipped"]["nds"] <= 1 and r["steps"] == len(r["scenes"]) * 3  # 1 epoch of 3 key frames a scene
    small = {r["fraction"]: set(r["scenes"]) for r in res["runs"] if r["init"] == "scratch"}
    assert small[0.5] < small[1.0]
    out = tmp_path / "de"
    assert (out / "nds_vs_labels.png").stat().st_size > 1000
    assert "## NDS and mAP vs label fraction" in (out / "report.md").read_text()
    again = run_experiment(opt)  # everything is kept: a re-run reads it back
    assert json.dumps(again["runs"]) == json.dumps(res["runs"])
    # converged runs beside them: the same world and pre-training, a held-out train scene chooses each checkpoint
    conv = run_experiment(ExperimentOptions(**{**opt.__dict__, "schedule": "converge", "converge_steps": 6,
                                               "converge_eval_every": 2, "converge_patience": 1, "holdout_scenes": 1,
                                               "arms": ("gs", "scratch")}))
    assert len(conv["runs"]) == 4
    for r in conv["runs"]:
        assert len(r["holdout"]) == 1 and r["holdout"][0] not in r["scenes"]
        assert r["best_step"] in [s for s, _ in r["val_curve"]] and r["best_step"] <= r["steps"] <= 6
        assert isinstance(r["converged"], bool)
    assert (out / "results_converge.json").exists() and (out / "validation_curves.png").stat().st_size > 1000
    assert "held out of every fine-tune" in (out / "report_converge.md").read_text()
    assert json.loads((out / "results.json").read_text())["runs"] == res["runs"]  # the short-budget answer stays
    # a world written by an earlier toolkit (no world_version): rebuilt, and nothing derived from it is reused;
    # the map task on the same world
    readme = out / "data" / "synth" / "visionpad_gt" / "README.json"
    r = json.loads(readme.read_text())
    r.pop("world_version")
    readme.write_text(json.dumps(r))
    (out / "finetune" / "marker").write_text("derived from the earlier world")
    res = run_experiment(ExperimentOptions(**{**opt.__dict__, "task": "map", "arms": ("gs", "scratch")}))
    assert not (out / "finetune" / "marker").exists() and json.loads(readme.read_text())["world_version"] >= 2
    assert len(res["runs"]) == 4 and all(0 <= r["model_grid"]["bevfusion"]["miou"] <= 1 for r in res["runs"])
    assert (out / "miou_vs_labels.png").exists() and "lanes_IoU" in (out / "report.md").read_text()


def test_map_summary_uses_the_map_views_and_leaves_absent_classes_out():
    runs = []
    for (f, init), vals in {(0.5, "pretrained"): [0.40, 0.44], (0.5, "scratch"): [0.20, 0.22]}.items():
        for s, v in enumerate(vals):
            b = {"miou": v, "iou_per_class": {"drivable_area": v + 0.3, "ped_crossing": v / 2, "walkway": v,
                                              "stop_line": None if s else 0.01, "carpark_area": None,
                                              "divider": v / 3}}
            u = {"iou": {"lanes": v / 4, "drivable": v + 0.2}}
            runs.append({"fraction": f, "init": init, "seed": s, "model_grid": {"bevfusion": b, "uniad": u},
                         "whole_canvas": {"bevfusion": {**b, "miou": v / 2}, "uniad": u}})
    res = {"options": {"task": "map"}, "runs": runs}
    s = summarise(res)
    assert s[(0.5, "pretrained")]["mIoU"][0] == pytest.approx(0.42) and s[(0.5, "scratch")]["lanes_IoU"][0] == \
        pytest.approx(0.0525)
    assert "stop_line" not in s[(0.5, "scratch")] and "walkway" in s[(0.5, "scratch")]  # absent in a run: no column
    assert summarise(res, "whole_canvas")[(0.5, "scratch")]["mIoU"][0] == pytest.approx(0.105)
    assert "**helps**" in verdicts(res)[0] and "lanes_IoU" in verdicts(res, metric="lanes_IoU")[0]


def test_occupancy_summary_uses_the_occupancy_views():
    runs = []
    for (f, init), vals in {(0.1, "pretrained"): [0.30, 0.32], (0.1, "scratch"): [0.10, 0.12]}.items():
        for s, v in enumerate(vals):
            m = {"miou": v, "geometry_iou": v + 0.2, "free_iou": 0.9}
            runs.append({"fraction": f, "init": init, "seed": s, "model_grid": m, "occ3d": {**m, "miou": v / 2}})
    res = {"options": {"task": "occupancy"}, "runs": runs}
    s = summarise(res)
    assert s[(0.1, "pretrained")]["mIoU"][0] == pytest.approx(0.31)
    assert set(s[(0.1, "scratch")]) == {"mIoU", "IoU_geo", "IoU_free"}
    assert summarise(res, "occ3d")[(0.1, "scratch")]["mIoU"][0] == pytest.approx(0.055)
    v = verdicts(res)
    assert "mIoU" in v[0] and "**helps**" in v[0]
    assert table(res)[0] == "| labels | init | mIoU | IoU_geo | IoU_free | seeds |"


def test_per_class_table_averages_the_devkit_ap_over_seeds():
    from visionpad.train.data_efficiency import class_table

    runs = []
    for init, aps in (("pretrained", (0.2, 0.4)), ("scratch", (0.1, 0.1))):
        for s, ap in enumerate(aps):
            m = {"ap_per_class": {"car": ap, "bus": 0.0}, "classes_present": ["car"],
                 "tp_errors": {"orient_err": 1.0 + s}}
            runs.append({"fraction": 0.5, "init": init, "seed": s, "clipped": m})
    t = class_table({"runs": runs}, "clipped")
    assert t[0] == "| labels | init | car | mAOE rad |"
    assert t[2] == "| 0.5 | gs (VisionPAD pre-training) | 0.300 | 1.50 |" and t[3].startswith("| 0.5 | scratch | 0.100")


def test_per_class_table_for_occupancy_averages_the_iou_of_classes_with_ground_truth():
    from visionpad.train.data_efficiency import class_table

    runs = []
    for init, cars in (("pretrained", (0.1, 0.3)), ("scratch", (0.0, 0.0))):
        for s, car in enumerate(cars):
            m = {"iou_per_class": {"car": car, "terrain": 0.5 + s / 10, "vegetation": None},
                 "geometry_iou": 0.4 + s / 10}
            runs.append({"fraction": 0.25, "init": init, "seed": s, "model_grid": m})
    t = class_table({"runs": runs}, "model_grid")
    assert t[0] == "| labels | init | car | terrain | IoU_geo |"  # vegetation (no ground truth) is left out
    assert t[2] == "| 0.25 | gs (VisionPAD pre-training) | 0.200 | 0.550 | 0.450 |"
    assert t[3] == "| 0.25 | scratch | 0.000 | 0.550 | 0.450 |"
