"""Pre-training loop: exact resume, refused incompatible resume, non-finite handling, outputs."""

import json

import pytest
import torch

from visionpad.config import make_config
from visionpad.train.checkpoint import ResumeError, check_compatible, load_checkpoint
from visionpad.train.recipe import NonFiniteError
from visionpad.train.pretrain import run_pretrain
import numpy as np

TINY = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
        "vel_hidden=8", "gs_hidden=16", "warmup_steps=2", "log_every=1", "preview_every=2", "ckpt_every=100",
        "schedule_steps=6", "bev_rot_deg=5"]


def cfg_for(steps, extra=()):
    return make_config("cpu-tiny", TINY + [f"max_steps={steps}"] + list(extra))


def losses(run):
    return [json.loads(l)["total"] for l in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_resume_is_exact(shards, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    run_pretrain(cfg_for(6), str(shards), str(a))
    run_pretrain(cfg_for(3), str(shards), str(b))
    run_pretrain(cfg_for(6), str(shards), str(b), resume=True)
    assert losses(a) == losses(b) and len(losses(a)) == 6
    pa, pb = load_checkpoint(a / "checkpoints" / "last.pt"), load_checkpoint(b / "checkpoints" / "last.pt")
    for k in pa["model"]:
        assert torch.equal(pa["model"][k], pb["model"][k]), k
    assert pa["data"] == pb["data"] and pa["step"] == pb["step"] == 6
    assert (a / "config.json").exists() and (a / "scenes.json").exists() and list((a / "previews").glob("*.png"))
    assert json.loads((a / "config.json").read_text())["max_steps"] == 6


def test_resume_refused_for_incompatible_config(shards, tmp_path):
    run = tmp_path / "r"
    run_pretrain(cfg_for(1), str(shards), str(run))
    with pytest.raises(ResumeError, match="lr"):
        run_pretrain(cfg_for(2, ["lr=1e-3"]), str(shards), str(run), resume=True)
    with pytest.raises(ResumeError, match="--resume"):
        run_pretrain(cfg_for(2), str(shards), str(run))


def test_checkpoint_without_a_key_added_since_resumes_and_other_gaps_are_refused():
    cfg = make_config("cpu-tiny").to_dict()
    older = {k: v for k, v in cfg.items() if k != "threads"}  # written before config.ADDED's key existed
    check_compatible(older, cfg)
    with pytest.raises(ResumeError, match="w_vel_sparsity"):  # any other missing key is a difference
        check_compatible({k: v for k, v in cfg.items() if k != "w_vel_sparsity"}, cfg)
    with pytest.raises(ResumeError, match="w_vel_sparsity"):  # and a real change of it is refused
        check_compatible(cfg, {**cfg, "w_vel_sparsity": 0.1})
    with pytest.raises(ResumeError, match="mask_ratio"):
        check_compatible(cfg, {**cfg, "mask_ratio": 0.0})


def test_nonfinite_steps_skipped_then_stop(shards, tmp_path, monkeypatch):
    import visionpad.train.tasks.pretrain.task as tp

    real = tp.pretrain_losses
    calls = {"n": 0}

    def flaky(cfg, batch, out, diagnostics=None):
        calls["n"] += 1
        L = real(cfg, batch, out, diagnostics)
        if calls["n"] == 2 or calls["n"] >= 4:
            L["total"] = L["total"] * float("nan")
        return L

    monkeypatch.setattr(tp, "pretrain_losses", flaky)
    run = tmp_path / "nan"
    with pytest.raises(NonFiniteError, match="3 non-finite steps in a row"):
        run_pretrain(cfg_for(10, ["nonfinite_patience=3"]), str(shards), str(run))
    recs = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["skipped"] for r in recs][:2] == [False, True]
    ck = load_checkpoint(run / "checkpoints" / "last.pt")
    assert all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())


def test_a_run_folder_with_an_earlier_run_is_refused_unless_resume_or_overwrite(shards, tmp_path):
    run = tmp_path / "r"
    (run / "checkpoints").mkdir(parents=True)
    (run / "metrics.jsonl").write_text('{"step": 1, "total": 9.0}\n')  # killed before its first checkpoint
    stale = run / "checkpoints" / ".last.pt.tmp.4242"                   # a killed checkpoint write
    stale.write_bytes(b"partial")
    with pytest.raises(ResumeError, match="--overwrite"):
        run_pretrain(cfg_for(2), str(shards), str(run))
    assert (run / "metrics.jsonl").read_text() == '{"step": 1, "total": 9.0}\n'  # nothing was changed
    run_pretrain(cfg_for(2), str(shards), str(run), overwrite=True)
    recs = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == [1, 2] and recs[0]["total"] != 9.0  # the old record is gone, not appended to
    assert not stale.exists()


def test_every_gaussian_filtered_out_is_a_skipped_step_not_a_crash(shards, tmp_path):
    """tanh(-20) < 0: the decoder's opacities are all <= 0 and nothing is rendered, so the loss has no graph.
    The watchdog counts those steps as non-finite and stops after ``nonfinite_patience`` with a message."""
    cfg = cfg_for(6, ["opacity_init_bias=-20", "nonfinite_patience=2"])
    with pytest.raises(NonFiniteError, match="2 non-finite steps in a row"):
        run_pretrain(cfg, str(shards), str(tmp_path / "r"))
    rows = [json.loads(l) for l in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert rows and all(r["skipped"] for r in rows)  # the stopping step itself raises before its record
    assert (tmp_path / "r" / "checkpoints" / "last.pt").exists()


def test_collapse_watch_warns_once_after_patience_steps_without_a_covered_pixel(caplog):
    from visionpad.train.tasks.pretrain.task import CollapseWatch

    w = CollapseWatch(patience=3)
    with caplog.at_level("WARNING"):
        fired = [w.update(c) for c in (0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)]
    assert fired == [False] * 5 + [True] + [False] * 6  # the covered step resets the count; one warning per run
    assert sum("collapsed to empty space" in r.message for r in caplog.records) == 1


def test_coverage_is_logged_and_an_empty_render_is_reported(shards, tmp_path, monkeypatch, caplog):
    """Every step logs the render's coverage; nothing rendered (every Gaussian filtered out) is coverage 0, and
    EMPTY_PATIENCE such steps in a row give the collapse warning."""
    from visionpad.train.tasks.pretrain import task

    with caplog.at_level("WARNING"):
        run_pretrain(cfg_for(3), str(shards), str(tmp_path / "ok"))
    assert not any("collapsed" in r.message for r in caplog.records)
    cov = [json.loads(line)["coverage"] for line in (tmp_path / "ok" / "metrics.jsonl").read_text().splitlines()]
    assert len(cov) == 3 and all(0 <= c <= 1 for c in cov) and max(cov) > 0
    monkeypatch.setattr(task, "EMPTY_PATIENCE", 2)
    with caplog.at_level("WARNING"), pytest.raises(NonFiniteError):
        run_pretrain(cfg_for(6, ["opacity_init_bias=-20", "nonfinite_patience=3"]), str(shards), str(tmp_path / "r"))
    rows = [json.loads(line) for line in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert [r["coverage"] for r in rows] == [0.0, 0.0]
    assert sum("collapsed to empty space" in r.message for r in caplog.records) == 1


def test_pretrain_with_lidar_depth_trains_the_term(shards, tmp_path):
    from visionpad.train.pretrain import run_pretrain

    tiny = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
            "vel_hidden=8", "gs_hidden=16", "warmup_steps=0", "log_every=1", "preview_every=0", "ckpt_every=100",
            "lr=5e-3", "w_lidar_depth=1.0", "w_img=0", "w_vel=0", "w_pc=0", "use_velocity=False",
            "use_photometric=False", "max_steps=30", "bev_rot_deg=0"]
    run_pretrain(make_config("cpu-tiny", tiny), str(shards), str(tmp_path / "r"))
    import json

    recs = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    ld = [r["lidar_depth"] for r in recs if "lidar_depth" in r]
    assert len(ld) == 30 and np.mean(ld[-5:]) < 0.7 * np.mean(ld[:5])
