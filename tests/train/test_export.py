"""``visionpad export``: the encoder as safetensors + a model card, loaded by ``finetune --init`` exactly as the
checkpoint it came from, and refused where it does not fit."""

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from tests.train.test_finetune import TINY, det_cfg, losses
from visionpad.cli.main import main
from visionpad.config import make_config
from visionpad.io_utils import sha256_file
from visionpad.model.encoder import ENCODER_PREFIXES
from visionpad.train.checkpoint import load_checkpoint
from visionpad.train.finetune import run_finetune
from visionpad.train.encoder_init import InitError, load_encoder
from visionpad.train.pretrain import run_pretrain
from visionpad.train.tasks.detection.task import detector


@pytest.fixture(scope="module")
def pretrained(det_shards, tmp_path_factory):
    run = tmp_path_factory.mktemp("pt") / "run"
    run_pretrain(make_config("cpu-tiny", TINY + ["max_steps=2", "schedule_steps=16"]), str(det_shards), str(run))
    return run / "checkpoints" / "last.pt"


def test_export_writes_the_encoder_and_a_card_and_init_loads_it_bit_for_bit(pretrained, det_shards, tmp_path,
                                                                            capsys):
    out = tmp_path / "export"
    assert main(["export", "--checkpoint", str(pretrained), "--out", str(out)]) == 0
    assert "exported" in capsys.readouterr().out
    ck = load_checkpoint(pretrained)
    tensors = load_file(str(out / "encoder.safetensors"))
    enc = {k: v for k, v in ck["model"].items() if k.startswith(ENCODER_PREFIXES)}
    assert set(tensors) == set(enc) and all(torch.equal(tensors[k], enc[k]) for k in enc)
    card = json.loads((out / "model_card.json").read_text())
    assert card["weights"]["sha256"] == sha256_file(out / "encoder.safetensors")
    assert card["encoder"]["grid_dims"] == [24, 24, 4] and card["training"]["steps"] == 2
    assert card["training"]["seconds"] > 0 and card["data"]["shards_fingerprint"] == ck["data"]["dataset"]
    assert card["data"]["scene_names"] and card["versions"]["torch"] == torch.__version__
    assert "encoder.safetensors" in (out / "model_card.md").read_text()
    # the card names the source checkpoint by its bytes, not by a folder of this machine
    assert card["source_checkpoint"] == {"file": pretrained.name, "sha256": sha256_file(pretrained)}
    assert str(pretrained.parent) not in (out / "model_card.json").read_text()
    # --init DIR, --init DIR/encoder.safetensors and --init CKPT give the same encoder and the same first loss
    models = {}
    for name, init in (("dir", out), ("file", out / "encoder.safetensors"), ("ckpt", pretrained)):
        torch.manual_seed(0)
        m = detector(det_cfg(init=str(init)))
        load_encoder(m, init, det_cfg(init=str(init)))
        models[name] = m.state_dict()
    for k in enc:
        assert torch.equal(models["dir"][k], enc[k]) and torch.equal(models["file"][k], enc[k])
        assert torch.equal(models["ckpt"][k], models["dir"][k])
    first = {}
    for name, init in (("dir", out), ("ckpt", pretrained)):
        run_finetune(det_cfg(init=str(init), steps=1), str(det_shards), str(tmp_path / f"ft_{name}"))
        first[name] = losses(tmp_path / f"ft_{name}")[0]
    assert first["dir"] == first["ckpt"]


def test_an_export_that_does_not_fit_is_refused(pretrained, tmp_path):
    out = tmp_path / "export"
    main(["export", "--checkpoint", str(pretrained), "--out", str(out)])
    weights, card_path = out / "encoder.safetensors", out / "model_card.json"
    card = json.loads(card_path.read_text())
    cfg = det_cfg(init=str(out))
    # a tensor removed (the card's sha256 kept): the bytes do not match the card
    tensors = load_file(str(weights))
    gone = sorted(tensors)[0]
    save_file({k: v for k, v in tensors.items() if k != gone}, str(weights))
    with pytest.raises(InitError, match="sha256 does not match model_card.json"):
        load_encoder(detector(cfg), out, cfg)
    # ... and with the card updated to those bytes: the missing tensor is named
    card_path.write_text(json.dumps({**card, "weights": {**card["weights"], "sha256": sha256_file(weights)}}))
    with pytest.raises(InitError, match=rf"encoder keys differ: missing \['{gone}'\]"):
        load_encoder(detector(cfg), out, cfg)
    # a card that states another grid
    main(["export", "--checkpoint", str(pretrained), "--out", str(out)])
    card = json.loads(card_path.read_text())
    card_path.write_text(json.dumps({**card, "encoder": {**card["encoder"], "grid_dims": [48, 48, 4]}}))
    with pytest.raises(InitError, match=r"grid_dims \(checkpoint \[48, 48, 4\], now \(24, 24, 4\)\)"):
        load_encoder(detector(cfg), out, cfg)
    card_path.write_text("{}")
    with pytest.raises(InitError, match="not a visionpad-encoder/1 model card"):
        load_encoder(detector(cfg), out, cfg)
    with pytest.raises(InitError, match="no model_card.json"):
        load_encoder(detector(cfg), tmp_path / "empty_dir" / "encoder.safetensors", cfg)
