"""``--init``: the encoder of a pre-training checkpoint, loaded strictly into a fine-tune model; and the
fine-tuned model of a checkpoint, for evaluation."""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from visionpad.config import ENCODER_KEYS, Config, config_from_dict, upgrade_dict
from visionpad.model.encoder import ENCODER_PREFIXES

from .checkpoint import ResumeError, check_finite, load_checkpoint
from .export import ExportError, is_export, read_export

logger = logging.getLogger(__name__)


class InitError(ValueError):
    pass


def _init_source(path) -> tuple[dict, dict]:
    """(saved encoder config, state dict) of an ``--init`` path: a pre-training checkpoint, or an export
    (``visionpad export``: its folder or its ``.safetensors`` file)."""
    if is_export(path):
        try:
            return read_export(path)
        except ExportError as e:
            raise InitError(str(e)) from None
    try:
        ck = load_checkpoint(Path(path))
    except ResumeError as e:  # unreadable, foreign, hostile or corrupt: --init refuses it
        raise InitError(str(e)) from None
    if not isinstance(ck, dict) or "model" not in ck or not isinstance(ck.get("config"), dict):
        raise InitError(f"{path}: not a VisionPAD checkpoint (no 'model' and 'config')")
    return upgrade_dict(ck["config"]), ck["model"]


def encoder_settings(checkpoint) -> tuple[str, dict]:
    """(preset, {encoder key: value}) of an ``--init`` checkpoint or export: what a fine-tune's config needs for
    the encoder to load (``ENCODER_KEYS``; the preset the pre-training started from, cpu-tiny when not recorded)."""
    saved, _ = _init_source(checkpoint)
    return str(saved.get("preset") or "cpu-tiny"), {k: saved[k] for k in ENCODER_KEYS if k in saved}


def load_encoder(model: torch.nn.Module, checkpoint, cfg: Config) -> list[str]:
    """Copy every encoder tensor (``ENCODER_PREFIXES``) of ``checkpoint`` (a pre-training checkpoint or an export)
    into ``model``; returns the keys left out (decoder, velocity head, ...), which are logged. Refused with InitError
    when the encoder's configuration differs (``ENCODER_KEYS``), when an encoder key is missing on either side, or
    when a shape differs."""
    saved, state = _init_source(checkpoint)
    mine = cfg.to_dict()
    norm = lambda v: tuple(v) if isinstance(v, list) else v
    diff = [f for f in ENCODER_KEYS if norm(saved.get(f)) != norm(mine[f])]
    if diff:
        raise InitError(f"{checkpoint}: its encoder differs from this run's in " +
                        ", ".join(f"{f} (checkpoint {saved.get(f)!r}, now {mine[f]!r})" for f in diff) +
                        " (leave out --preset and these keys: finetune then takes them from the checkpoint)")
    check_finite({k: v for k, v in state.items() if k.startswith(ENCODER_PREFIXES)}, checkpoint)
    enc = lambda keys: {k for k in keys if k.startswith(ENCODER_PREFIXES)}
    want, have = enc(model.state_dict()), enc(state)
    if want != have:
        raise InitError(f"{checkpoint}: encoder keys differ: missing {sorted(want - have)[:5]}, "
                        f"unexpected {sorted(have - want)[:5]}")
    own = model.state_dict()
    bad = [k for k in sorted(want) if own[k].shape != state[k].shape]
    if bad:
        raise InitError(f"{checkpoint}: encoder shapes differ: " +
                        ", ".join(f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in bad[:5]))
    missing, unexpected = model.load_state_dict({k: state[k] for k in want}, strict=False)
    assert not unexpected and not enc(missing)
    dropped = sorted(set(state) - want)
    logger.info("--init %s: loaded %d encoder tensors; dropped %d checkpoint tensors (%s)", checkpoint, len(want),
                len(dropped), ", ".join(sorted({k.split(".")[0] for k in dropped})) or "none")
    return dropped


def check_model_size(cfg: Config, state: dict, checkpoint) -> None:
    """InitError when the checkpoint's config describes a model with more parameters than its weights hold (a tiny
    file whose config asks for a huge network): the model is first built on the meta device, which allocates
    nothing."""
    from .tasks import fresh_model

    with torch.device("meta"):
        want = sum(p.numel() for p in fresh_model(cfg).parameters())
    have = sum(v.numel() for v in state.values() if isinstance(v, torch.Tensor))
    if want > have:
        raise InitError(f"{checkpoint}: its config describes a model of {want} parameters, its weights hold {have} "
                        "values: not a checkpoint of that model")


def load_trained(checkpoint, task: str, device="cpu"):
    """(model of ``task`` in eval mode, config) of a checkpoint; InitError for another task's (a pre-training
    checkpoint for ``task="pretrain"``, a fine-tune's for its task)."""
    ck = load_checkpoint(Path(checkpoint))
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise InitError(f"{checkpoint}: not a VisionPAD checkpoint (no 'model' and 'config')")
    cfg = config_from_dict(ck["config"])
    if cfg.task != task:
        what = "pre-training checkpoint" if task == "pretrain" else f"{task} fine-tune"
        raise InitError(f"{checkpoint}: a {cfg.task!r} checkpoint, not a {what}")
    check_finite(ck["model"], checkpoint)
    from .tasks import fresh_model

    check_model_size(cfg, ck["model"], checkpoint)
    model = fresh_model(cfg)
    model.load_state_dict(ck["model"])
    return model.to(device).eval(), cfg
