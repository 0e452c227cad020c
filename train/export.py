"""``visionpad export``: a pre-trained encoder in a form others can fine-tune without trusting a pickle.

``DIR/encoder.safetensors`` holds the encoder tensors (``model.encoder.ENCODER_PREFIXES``) under their names, in
the safetensors format (a JSON header and raw tensor bytes: reading it runs no code); ``DIR/model_card.json``
says what they are (the encoder config that fixes their shapes and meaning, the preset, how long and on what they
were trained, the loss weights, the last depth evaluation, versions, and the weights file's sha256);
``DIR/model_card.md`` is the same for a person. ``finetune --init DIR`` (or ``--init DIR/encoder.safetensors``)
reads both through :func:`read_export` with the checks a checkpoint gets (``train.encoder_init.load_encoder``).
"""

from __future__ import annotations

import json
import logging
import os
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import torch

from visionpad.config import ENCODER_KEYS, config_from_dict
from visionpad.io_utils import atomic_write_bytes, atomic_write_json, create_tmp, sha256_file
from visionpad.model.encoder import ENCODER_PREFIXES

from .checkpoint import ResumeError, check_finite, load_checkpoint

logger = logging.getLogger(__name__)
WEIGHTS_NAME = "encoder.safetensors"
CARD_NAME = "model_card.json"
CARD_MD_NAME = "model_card.md"
CARD_FORMAT = "visionpad-encoder/1"
LOSS_KEYS = ("w_img", "w_vel", "w_pc", "w_smooth", "w_lidar_depth", "w_spatial", "w_vel_sparsity")


class ExportError(ValueError):
    """An export folder or file that is not a usable encoder (missing file, changed bytes, foreign card)."""


def _version(pkg: str) -> str:
    try:
        return version(pkg)
    except PackageNotFoundError:
        return "unknown"


def _last_depth_evaluation(run: Path) -> dict | None:
    """The newest ``RUN/eval_depth_<split>.json`` (written by ``visionpad evaluate``), trimmed to its metrics."""
    files = sorted(run.glob("eval_depth_*.json"), key=lambda p: p.stat().st_mtime)
    if not files:
        return None
    r = json.loads(files[-1].read_text())
    return {"file": files[-1].name, "split": r.get("split"), "samples": r.get("samples"),
            "depth_lidar": r.get("depth_lidar", {}).get("metric"), "depth_exact": r.get("depth_exact", {}).get("metric")}


def export_encoder(checkpoint, out) -> dict:
    """Write ``out/encoder.safetensors``, ``model_card.json`` and ``model_card.md`` from a pre-training checkpoint;
    returns the card."""
    from safetensors.torch import save_file

    checkpoint, out = Path(checkpoint), Path(out)
    ck = load_checkpoint(checkpoint)
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise ResumeError(f"{checkpoint}: not a VisionPAD checkpoint (no 'model' and 'config')")
    cfg = config_from_dict(ck["config"])
    tensors = {k: v.detach().contiguous() for k, v in ck["model"].items() if k.startswith(ENCODER_PREFIXES)}
    if not tensors:
        raise ExportError(f"{checkpoint}: holds no encoder tensors ({', '.join(ENCODER_PREFIXES)})")
    check_finite(tensors, checkpoint)
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} is a file, not a folder")
    out.mkdir(parents=True, exist_ok=True)
    weights = out / WEIGHTS_NAME
    fd, tmp = create_tmp(weights)
    os.close(fd)
    try:
        save_file(tensors, str(tmp), metadata={"format": CARD_FORMAT})
        tmp.replace(weights)
    finally:
        tmp.unlink(missing_ok=True)
    run = checkpoint.resolve().parent.parent
    scenes = json.loads((run / "scenes.json").read_text()) if (run / "scenes.json").exists() else {}
    data = ck.get("data") or {}
    card = {
        "format": CARD_FORMAT,
        "encoder": {f: getattr(cfg, f) for f in ENCODER_KEYS},
        "preset": cfg.preset, "task": cfg.task,
        "training": {"steps": ck.get("step"), "seconds": ck.get("elapsed_s"), "seed": cfg.seed,
                     "loss_weights": {k: getattr(cfg, k) for k in LOSS_KEYS}, "loss_enabled": {
                         "velocity": cfg.use_velocity, "photometric": cfg.use_photometric}},
        "data": {"shards_fingerprint": data.get("dataset"), "train_split": cfg.train_split, "subset": cfg.subset,
                 "scene_names": scenes.get("scene_names"), "scene_tokens": scenes.get("scene_tokens", data.get("scenes")),
                 "cameras": data.get("channels")},
        "evaluation": _last_depth_evaluation(run),
        "versions": {"visionpad": _version("visionpad"), "torch": torch.__version__},
        "weights": {"file": WEIGHTS_NAME, "sha256": sha256_file(weights), "tensors": len(tensors),
                    "parameters": int(sum(t.numel() for t in tensors.values()))},
        # the checkpoint by its bytes and file name: a published card names no folder of the exporting machine
        "source_checkpoint": {"file": checkpoint.name, "sha256": sha256_file(checkpoint)},
    }
    atomic_write_json(out / CARD_NAME, card)
    atomic_write_bytes(out / CARD_MD_NAME, card_markdown(card).encode())
    logger.info("exported %d encoder tensors (%d parameters) to %s", len(tensors), card["weights"]["parameters"], out)
    return card


def _cameras(data: dict) -> str:
    """The cameras a run trained on, as the card says them (any number: the encoder has no per-camera weights)."""
    cams = data.get("cameras")
    if not cams:
        return "the rig's cameras (any number: no per-camera weights)"
    return f"{len(cams)} cameras ({', '.join(cams)}; the reference camera first, any other set works too)"


def card_markdown(card: dict) -> str:
    e, t, d, ev = card["encoder"], card["training"], card["data"], card["evaluation"]
    lines = ["# VisionPAD pre-trained encoder", "",
             f"Camera-only 3D encoder (ConvNeXt {tuple(e['backbone_depths'])} x {tuple(e['backbone_dims'])}, neck "
             f"{e['feat_channels']} ch at stride {e['feat_stride']}, input {e['input_size'][0]}x{e['input_size'][1]}) "
             f"lifting {_cameras(d)} into a {tuple(e['grid_dims'])} volume of {e['voxel_channels']} channels over "
             f"{tuple(e['grid_min'])} - {tuple(e['grid_max'])} m in the reference camera's ego frame, "
             f"{e['input_frames']} input frame(s). Preset `{card['preset']}`.", "",
             "## Training", "",
             f"- {t['steps']} steps, {t['seconds']:.0f} s of training, seed {t['seed']}" if t["seconds"] is not None
             else f"- {t['steps']} steps, seed {t['seed']}",
             "- loss weights: " + ", ".join(f"{k} {v:g}" for k, v in t["loss_weights"].items()),
             f"- data: shards {d['shards_fingerprint']}, split `{d['train_split'] or 'the version default'}`, "
             f"fraction {d['subset']:g}, {len(d['scene_tokens'] or [])} scene(s)", ""]
    if ev:
        m = ev["depth_lidar"] or {}
        lines += ["## Last evaluation", "", f"- rendered depth vs LiDAR on `{ev['split']}` ({ev['samples']} samples): "
                  + ", ".join(f"{k} {m[k]:.4f}" for k in ("abs_rel", "rmse", "a1") if k in m), ""]
    w = card["weights"]
    lines += ["## Files", "", f"- `{w['file']}`: {w['tensors']} tensors, {w['parameters']:,} parameters, sha256 "
              f"`{w['sha256']}`", f"- made with visionpad {card['versions']['visionpad']}, torch "
              f"{card['versions']['torch']}", "",
              "Fine-tune: `visionpad finetune --task detection --init THIS_FOLDER --shards S --labels F --out R` "
              "(the preset and overrides must give the encoder above).", ""]
    return "\n".join(lines)


def is_export(path) -> bool:
    """Whether an ``--init`` path names an export (its folder, or its ``.safetensors`` file)."""
    p = Path(path)
    return p.is_dir() or p.suffix == ".safetensors"


def read_export(path) -> tuple[dict, dict]:
    """(encoder config as the card states it, the encoder tensors) of an export folder or its weights file; the
    weights' sha256 must be the card's."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    p = Path(path)
    folder = p if p.is_dir() else p.parent
    weights = p if p.suffix == ".safetensors" else folder / WEIGHTS_NAME
    card_path = folder / CARD_NAME
    for f in (card_path, weights):
        if not f.is_file():
            raise ExportError(f"{path}: no {f.name} (an export folder holds {WEIGHTS_NAME} and {CARD_NAME})")
    try:
        card = json.loads(card_path.read_text())
    except ValueError as e:
        raise ExportError(f"{card_path}: not valid JSON ({e})") from None
    if not isinstance(card, dict) or card.get("format") != CARD_FORMAT or not isinstance(card.get("encoder"), dict):
        raise ExportError(f"{card_path}: not a {CARD_FORMAT} model card")
    want = card.get("weights", {}).get("sha256")
    if sha256_file(weights) != want:
        raise ExportError(f"{weights}: sha256 does not match {card_path.name} (changed or corrupt file)")
    try:
        tensors = load_file(str(weights))
    except (SafetensorError, OSError) as e:
        raise ExportError(f"{weights}: not a readable safetensors file ({e})") from None
    return card["encoder"], tensors
