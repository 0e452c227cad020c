"""Checkpoints: written atomically (temp + fsync + rename), holding everything an exact resume needs, and
checksummed: the file is ``MAGIC``, the sha256 of the payload in hex, a newline, then the ``torch.save``
payload; loading verifies it, so a flipped or truncated byte is refused instead of resumed from."""

from __future__ import annotations

import hashlib
import io
import random
from pathlib import Path

import numpy as np
import torch

from visionpad.config import upgrade_dict
from visionpad.io_utils import atomic_write_bytes

MAGIC = b"VISIONPAD-CHECKPOINT-SHA256 "

# Config keys that may differ when resuming (they bound or observe the run, not its maths); raster_backend: torch
# and cpp agree to rounding, gsplat wherever alpha <= 0.99 (tests/render)
RESUMABLE_CHANGES = {"max_steps", "log_every", "preview_every", "ckpt_every", "num_workers", "threads",
                     "nonfinite_patience", "raster_backend"}


class ResumeError(ValueError):
    pass


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])
    if s.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def save_checkpoint(path: Path, state: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    atomic_write_bytes(path, MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


def load_checkpoint(path: Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise ResumeError(f"no checkpoint at {path}")
    data = path.read_bytes()
    if not data.startswith(MAGIC):
        raise ResumeError(f"{path} is not a VisionPAD checkpoint (no {MAGIC.decode().strip()} header)")
    head, _, payload = data.partition(b"\n")
    if hashlib.sha256(payload).hexdigest().encode() != head[len(MAGIC):]:
        raise ResumeError(f"{path}: sha256 of the checkpoint does not match its header (corrupt or truncated file)")
    try:
        return torch.load(io.BytesIO(payload), map_location="cpu", weights_only=False)
    except Exception as e:  # a foreign file
        raise ResumeError(f"{path} is not a readable VisionPAD checkpoint ({type(e).__name__}: {e})") from e


def check_finite(state_dict: dict, path) -> None:
    """ResumeError naming the first tensor of ``state_dict`` holding NaN or inf."""
    for k, v in state_dict.items():
        if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise ResumeError(f"{path}: tensor {k!r} holds NaN or inf values; refusing to use this checkpoint")


def check_compatible(saved_cfg: dict, cfg: dict) -> None:
    """Refuse to resume under another configuration (the saved one read as ``config.upgrade_dict`` reads it)."""
    saved_cfg = upgrade_dict(saved_cfg)
    diff = sorted(k for k in set(saved_cfg) | set(cfg) if k not in RESUMABLE_CHANGES and saved_cfg.get(k) != cfg.get(k))
    if diff:
        lines = ", ".join(f"{k}: checkpoint {saved_cfg.get(k)!r} vs now {cfg.get(k)!r}" for k in diff)
        raise ResumeError(f"cannot resume: the configuration differs from the checkpoint's ({lines}); "
                          f"only {sorted(RESUMABLE_CHANGES)} may change")
