"""The README's main command end to end at toy size: synth -> prep -> pretrain -> evaluate -> report."""

import json

import pytest

from visionpad.train.demo import DemoOptions, run_demo
from visionpad.train.demo_report import velocity_verdict


def test_velocity_verdict_compares_with_the_zero_velocity_baseline():
    v = {"epe_dynamic": 7.0, "epe_dynamic_zero_baseline": 6.5, "epe_static": 2.0}
    assert "**NOT learned**" in velocity_verdict({"velocity": v})[0]
    assert "**learned**" in velocity_verdict({"velocity": {**v, "epe_dynamic": 3.0}})[0]
    assert "static" not in velocity_verdict({"velocity": {**v, "epe_static": None}})[0]
    assert velocity_verdict({}) == [] and velocity_verdict({"velocity": {**v, "epe_dynamic": None}}) == []


@pytest.mark.slow
def test_demo_end_to_end(tmp_path):
    opt = DemoOptions(out=str(tmp_path / "demo"), scenes=3, seconds=2.0, width=64, height=36, steps=3, workers=1,
                      overrides=("input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,4)", "voxel_channels=8",
                                 "feat_channels=8", "vel_hidden=8", "gs_hidden=16", "preview_every=2", "warmup_steps=1"))
    res = run_demo(opt)
    report = (tmp_path / "demo" / "report.md").read_text()
    assert "untrained (same init)" in report and "pre-trained" in report and "loss_curve.png" in report
    assert (tmp_path / "demo" / "loss_curve.png").stat().st_size > 1000
    assert json.loads((tmp_path / "demo" / "metrics_trained.json").read_text())["split"] == "mini_val"
    assert res["trained"]["depth_lidar"]["images"] > 0
    # a second run reuses the world and shards and resumes (nothing left to train)
    res2 = run_demo(opt)
    assert res2["trained"]["depth_lidar"] == res["trained"]["depth_lidar"]


def test_a_world_written_before_an_option_existed_is_still_the_same_world(tmp_path):
    """A SynthOptions field added later (its default reproduces the earlier world) is absent from an older world's
    README: that world still counts as done; another value of it, or of any other option, does not."""
    import json
    from dataclasses import replace

    from visionpad.synth import SynthOptions
    from visionpad.synth import gt as synth_gt
    from visionpad.synth.writer import WORLD_VERSION
    from visionpad.synth import world_matches as _synth_done

    opt = SynthOptions(out=str(tmp_path))
    readme = synth_gt.readme_path(tmp_path)
    readme.parent.mkdir(parents=True)
    older = {k: v for k, v in json.loads(json.dumps(opt.__dict__)).items() if k != "placeholder"}
    readme.write_text(json.dumps({"world_version": WORLD_VERSION, "options": older}))
    assert _synth_done(tmp_path, opt)
    assert not _synth_done(tmp_path, replace(opt, placeholder=True))
    assert not _synth_done(tmp_path, replace(opt, scenes=opt.scenes + 1))
