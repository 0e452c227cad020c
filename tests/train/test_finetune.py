"""Detection fine-tuning: label fractions, --init rules, loss goes down, exact resume, evaluation."""

import json

import pytest
import torch

from visionpad.config import ConfigError, make_config
from visionpad.model.encoder import ENCODER_PREFIXES
from visionpad.train.checkpoint import load_checkpoint, save_checkpoint
from visionpad.train.finetune import run_finetune
from visionpad.train.encoder_init import InitError, load_encoder
from visionpad.datasets import Boxes
from visionpad.train import build
from visionpad.train.tasks.detection.task import detector

TINY = ["input_size=(64,36)", "grid_dims=(24,24,4)", "voxel_channels=8", "feat_channels=8", "vel_hidden=8",
        "gs_hidden=16", "det_hidden=16", "warmup_steps=2", "log_every=1", "preview_every=3", "ckpt_every=100",
        "bev_rot_deg=10", "bev_flip=true", "lr=3e-3"]


def cfg_maker(task: str, *head):
    """``make(extra, steps, init, schedule)`` -> a tiny fine-tune config of ``task`` (``head``: its head's keys)."""
    base = TINY if task == "detection" else [t for t in TINY if not t.startswith("det_")] + list(head)

    def make(extra=(), steps=4, init="scratch", schedule=16):
        return make_config("cpu-tiny", base + [f"task={task}", f"init={init}", f"max_steps={steps}",
                                               f"schedule_steps={schedule}", *extra])
    return make


det_cfg = cfg_maker("detection")


def losses(run):
    return [json.loads(l)["total"] for l in (run / "metrics.jsonl").read_text().splitlines()]


def _pretrain_checkpoint(path, extra=()):
    cfg = make_config("cpu-tiny", TINY + list(extra))
    torch.manual_seed(cfg.seed)
    m = build.pretrain_model(cfg)
    save_checkpoint(path, {"model": m.state_dict(), "config": cfg.to_dict(), "step": 0})
    return m


def test_label_fractions_nest_and_never_hold_a_val_scene(det_shards):
    from nuscenes.utils.splits import create_splits_scenes

    val = set(create_splits_scenes(verbose=False)["val"])
    prev = set()
    sizes = []
    for f in (0.1, 0.25, 0.5, 1.0):
        ds = build.dataset(det_cfg([f"subset={f}"]), str(det_shards), "train", fields=(Boxes(),))
        names = set(ds.scene_names)
        assert prev <= names and not names & val
        prev = names
        sizes.append(len(names))
    assert sizes == [1, 1, 2, 4]  # ceil(f * 4 train scenes), at least one
    with pytest.raises(ConfigError, match="labels"):
        det_cfg(["labels=0"])


def test_scratch_starts_from_the_pretraining_seed_and_init_loads_every_encoder_key(tmp_path):
    pre = _pretrain_checkpoint(tmp_path / "pt.pt")
    cfg = det_cfg()
    torch.manual_seed(cfg.seed)
    scratch = detector(cfg)
    enc = {k: v for k, v in pre.state_dict().items() if k.startswith(ENCODER_PREFIXES)}
    assert len(enc) > 20
    for k, v in enc.items():
        assert torch.equal(scratch.state_dict()[k], v), k
    torch.manual_seed(123)
    other = detector(cfg)
    assert not torch.equal(other.state_dict()["backbone.stem.0.weight"], enc["backbone.stem.0.weight"])
    dropped = load_encoder(other, tmp_path / "pt.pt", cfg)
    for k, v in enc.items():
        assert torch.equal(other.state_dict()[k], v), k
    assert dropped and all(k.startswith(("decoder.", "velocity_head.")) for k in dropped)


def test_init_refuses_a_mismatched_or_foreign_checkpoint(tmp_path):
    _pretrain_checkpoint(tmp_path / "pt.pt", ["voxel_channels=16"])
    with pytest.raises(InitError, match=r"voxel_channels \(checkpoint 16, now 8\)"):
        load_encoder(detector(det_cfg()), tmp_path / "pt.pt", det_cfg())
    ck = load_checkpoint(tmp_path / "pt.pt")
    ck["config"]["voxel_channels"] = 8  # config says 8 but the tensors are 16 wide
    save_checkpoint(tmp_path / "lie.pt", ck)
    with pytest.raises(InitError, match="encoder shapes differ: view_transform"):
        load_encoder(detector(det_cfg()), tmp_path / "lie.pt", det_cfg())
    torch.save({"weights": 1}, tmp_path / "foreign.pt")
    with pytest.raises(InitError, match="not a VisionPAD checkpoint"):
        load_encoder(detector(det_cfg()), tmp_path / "foreign.pt", det_cfg())


@pytest.mark.slow
def test_finetune_lowers_the_loss_and_resumes_exactly(det_shards, tmp_path):
    _pretrain_checkpoint(tmp_path / "pt.pt")
    run = tmp_path / "long"
    run_finetune(det_cfg(steps=16, init=str(tmp_path / "pt.pt")), str(det_shards), str(run))
    L = losses(run)
    assert len(L) == 16 and sum(L[-4:]) < 0.9 * sum(L[:4]), L
    assert list((run / "previews").glob("*.png"))
    scenes = json.loads((run / "scenes.json").read_text())["scene_names"]
    assert len(scenes) == 4
    check_exact_resume(det_cfg, det_shards, tmp_path)


def check_init_loads_the_encoder(make_model, make_cfg, tmp_path):
    """--init copies every encoder tensor of a pre-training checkpoint into a fine-tune model and refuses one whose
    encoder differs."""
    pre = _pretrain_checkpoint(tmp_path / "pt.pt")
    torch.manual_seed(99)
    m = make_model(make_cfg())
    load_encoder(m, tmp_path / "pt.pt", make_cfg())
    for k, v in pre.state_dict().items():
        if k.startswith(ENCODER_PREFIXES):
            assert torch.equal(m.state_dict()[k], v), k
    _pretrain_checkpoint(tmp_path / "other.pt", ["voxel_channels=16"])
    with pytest.raises(InitError, match="voxel_channels"):
        load_encoder(make_model(make_cfg()), tmp_path / "other.pt", make_cfg())


def check_loss_falls(cfg, shards, run, ratio: float, terms=()) -> None:
    """A 16-step fine-tune: the last 4 losses sum to under ``ratio`` x the first 4; ``terms`` are logged; previews."""
    run_finetune(cfg, str(shards), str(run))
    L = losses(run)
    assert len(L) == 16 and sum(L[-4:]) < ratio * sum(L[:4]), L
    rec = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    assert all(t in rec for t in terms), rec
    assert list((run / "previews").glob("*.png"))


def check_exact_resume(make_cfg, shards, tmp_path, run=run_finetune):
    """5 steps in one go == 2 steps, then resumed to 5: same losses, same weights (``run``: the training entry)."""
    a, b = tmp_path / "a", tmp_path / "b"
    run(make_cfg(steps=5), str(shards), str(a))
    run(make_cfg(steps=2), str(shards), str(b))
    run(make_cfg(steps=5), str(shards), str(b), resume=True)
    assert losses(a) == losses(b)
    pa, pb = load_checkpoint(a / "checkpoints" / "last.pt"), load_checkpoint(b / "checkpoints" / "last.pt")
    for k in pa["model"]:
        assert torch.equal(pa["model"][k], pb["model"][k]), k


def test_evaluate_detection_end_to_end(det_shards, tmp_path):
    from visionpad.train.tasks.detection.task import evaluate_detection, format_detection

    run = tmp_path / "ft"
    run_finetune(det_cfg(steps=2), str(det_shards), str(run))
    res = evaluate_detection(run / "checkpoints" / "last.pt", str(det_shards), pictures=1)
    assert res["split"] == "val" and res["samples"] == 3
    sub = json.loads((run / "eval_detection_val" / "results_nusc.json").read_text())
    assert len(sub["results"]) == 3 and sub["meta"]["use_camera"] and not sub["meta"]["use_lidar"]
    for key in ("official", "clipped"):
        assert 0 <= res[key]["nds"] <= 1 and 0 <= res[key]["map"] <= 1
    assert res["clipped"]["class_range_m"]["car"] == 24.0 and res["official"]["class_range_m"]["car"] == 50
    assert len(list((run / "eval_detection_val" / "pictures").glob("*.png"))) == 2
    assert "NDS" in format_detection(res)


def test_cli_finetune_errors_are_one_line(det_shards, tmp_path, capsys):
    from visionpad.cli.main import main

    _pretrain_checkpoint(tmp_path / "pt.pt", ["voxel_channels=16"])
    rc = main(["finetune", "--shards", str(det_shards), "--out", str(tmp_path / "r"), "--init", str(tmp_path / "pt.pt"),
               "--max-steps", "1", *TINY])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("error: ") and "voxel_channels" in err[-1]
    rc = main(["finetune", "--shards", str(det_shards), "--out", str(tmp_path / "r2"), "--init", "scratch",
               "--labels", "1.5"])
    assert rc == 2 and "labels" in capsys.readouterr().err


def test_checkpoints_are_checksummed_and_non_finite_ones_refused(tmp_path, shards, capsys):
    from visionpad.cli.main import main
    from visionpad.train.checkpoint import MAGIC, ResumeError, check_finite
    from visionpad.train.tasks.pretrain.evaluation import load_model

    m = _pretrain_checkpoint(tmp_path / "pt.pt")
    data = (tmp_path / "pt.pt").read_bytes()
    assert data.startswith(MAGIC)
    ck = load_checkpoint(tmp_path / "pt.pt")
    assert all(torch.equal(ck["model"][k], v) for k, v in m.state_dict().items())
    # one flipped byte inside the tensor data, and a truncated file: both refused by name
    for name, bad in (("flip.pt", data[:-500] + bytes([data[-500] ^ 1]) + data[-499:]), ("cut.pt", data[:-1000])):
        (tmp_path / name).write_bytes(bad)
        with pytest.raises(ResumeError, match=rf"{name}: sha256 of the checkpoint does not match"):
            load_checkpoint(tmp_path / name)
    # a file without the header (a bare torch file) is not a checkpoint of this toolkit
    torch.save(ck, tmp_path / "old.pt")
    with pytest.raises(ResumeError, match="old.pt is not a VisionPAD checkpoint"):
        load_checkpoint(tmp_path / "old.pt")
    # NaN weights: refused by --init, by evaluate, and by name
    ck["model"]["view_transform.out.0.weight" if "view_transform.out.0.weight" in ck["model"] else
                next(k for k in ck["model"] if k.startswith("view_transform."))].fill_(float("nan"))
    save_checkpoint(tmp_path / "nan.pt", ck)
    with pytest.raises(ResumeError, match="tensor 'view_transform.* holds NaN or inf"):
        check_finite(ck["model"], "x")
    with pytest.raises(ResumeError, match="NaN or inf"):
        load_model(tmp_path / "nan.pt")
    with pytest.raises(ResumeError, match="NaN or inf"):
        load_encoder(detector(det_cfg()), tmp_path / "nan.pt", det_cfg())
    rc = main(["evaluate", "--checkpoint", str(tmp_path / "flip.pt"), "--shards", str(shards)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("error: ") and "sha256" in err[-1]
