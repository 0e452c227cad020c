"""The run's pictures and report: labelled previews, the loss curve, the demo report after a resume."""

import dataclasses
import json

import numpy as np
import pytest


def test_preview_has_labelled_rows_and_scales(monkeypatch):
    import torch

    from visionpad.config import make_config
    from visionpad.train.tasks.pretrain import pictures as previews

    V, H, W = 2, 9, 16
    out = {"target": torch.rand(1, V, 3, H, W), "color": torch.rand(1, V, 3, H, W),
           "expected_depth": torch.rand(1, V, 1, H, W) * 30, "alpha": torch.ones(1, V, 1, H, W),
           "pc_error": torch.rand(1, V, 1, H, W)}
    texts = []
    real = previews.cv2.putText
    monkeypatch.setattr(previews.cv2, "putText", lambda img, s, *a, **k: (texts.append(s), real(img, s, *a, **k)))
    img = previews.preview_grid({}, out, make_config(), ["CAM_FRONT", "CAM_BACK"], "title")
    rows = 4  # input, rendered RGB, depth, residual (no warp in this output)
    tile_h = H * previews.TILE_SCALE
    assert img.shape[0] == 2 * previews.HEADER_H + rows * tile_h + 2 * previews.BAR_H
    assert img.shape[1] == previews.LABEL_W + V * W * previews.TILE_SCALE
    for t in ("input view", "rendered RGB", "rendered depth", "photometric residual", "CAM_FRONT", "CAM_BACK",
              "0 m", "40 m", "title"):
        assert t in texts, t
    # the label column is drawn (not black) beside every row; the tiles hold the images
    assert img[2 * previews.HEADER_H:2 * previews.HEADER_H + tile_h, :previews.LABEL_W].max() > 0


def test_loss_curve_smoothing_starts_at_the_first_step():
    from visionpad.train.demo_report import _smooth

    y = np.array([4.0, 2.0, 6.0, 8.0, 10.0])
    assert np.allclose(_smooth(y, 2), [4.0, 3.0, 4.0, 7.0, 9.0])
    assert len(_smooth(y, 30)) == len(y)


@pytest.mark.slow
def test_report_counts_the_whole_training_time_after_a_resume(tmp_path, monkeypatch):
    from visionpad.train.demo import DemoOptions, run_demo
    from visionpad.train.recipe import run_training

    opt = DemoOptions(out=str(tmp_path / "demo"), scenes=3, seconds=2.0, width=64, height=36, steps=4, workers=1,
                      overrides=("input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,4)", "voxel_channels=8",
                                 "feat_channels=8", "vel_hidden=8", "gs_hidden=16", "preview_every=0", "warmup_steps=1",
                                 "ckpt_every=2"))
    import visionpad.train.pretrain as pt

    calls = []

    def stop_at_2(cfg, build, out, **kw):  # the first call stops after 2 steps, as a killed run would
        if not calls:
            calls.append(1)
            return run_training(dataclasses.replace(cfg, max_steps=2), build, out, **kw)
        return run_training(cfg, build, out, **kw)

    monkeypatch.setattr(pt, "run_training", stop_at_2)
    run_demo(opt)
    assert "resumed" not in (tmp_path / "demo" / "report.md").read_text().split("## Held-out")[0]
    second = run_demo(opt)
    report = (tmp_path / "demo" / "report.md").read_text()
    rows = [json.loads(l) for l in (tmp_path / "demo" / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert second["train_seconds"] == pytest.approx(rows[-1]["elapsed_s"], rel=0.5)
    # the resumed run's total carries the first call's time (step 2's cumulative elapsed) and adds its own steps';
    # compared within one run's own clock, not against another call's wall time (that varies with the machine's load)
    assert second["train_seconds"] > rows[1]["elapsed_s"] and rows[-1]["elapsed_s"] > rows[1]["elapsed_s"]
    assert "4 steps in" in report and "resumed at step 2" in report
    assert "Time per stage in this call: synth reused" in report
    assert (tmp_path / "demo" / "heldout_before_after.png").stat().st_size > 1000
