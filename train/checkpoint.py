"""Checkpoints: written atomically (temp + fsync + rename), holding everything an exact resume needs."""

from __future__ import annotations

import io
import os
import random
from pathlib import Path

import numpy as np
import torch

from visionpad.config import Config
from visionpad.io_utils import fsync_dir, tmp_path_for

# Config keys that may differ when resuming (they bound or observe the run, not its maths).
RESUMABLE_CHANGES = {"max_steps", "log_every", "preview_every", "ckpt_every", "num_workers", "nonfinite_patience"}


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
    tmp = tmp_path_for(path)
    with open(tmp, "wb") as f:
        f.write(buf.getbuffer())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def load_checkpoint(path: Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise ResumeError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # a truncated or foreign file
        raise ResumeError(f"{path} is not a readable VisionPAD checkpoint ({type(e).__name__}: {e})") from e


def check_compatible(saved_cfg: dict, cfg: dict) -> None:
    """Refuse to resume under another configuration. A key the checkpoint lacks was added to Config
    later, with a default that keeps the earlier behaviour, so it counts as that default (as
    ``config_from_dict`` reads it)."""
    saved_cfg = {**Config().to_dict(), **saved_cfg}
    diff = sorted(k for k in set(saved_cfg) | set(cfg) if k not in RESUMABLE_CHANGES and saved_cfg.get(k) != cfg.get(k))
    if diff:
        lines = ", ".join(f"{k}: checkpoint {saved_cfg.get(k)!r} vs now {cfg.get(k)!r}" for k in diff)
        raise ResumeError(f"cannot resume: the configuration differs from the checkpoint's ({lines}); "
                          f"only {sorted(RESUMABLE_CHANGES)} may change")
