"""Checkpoints: written atomically (temp + fsync + rename), holding everything an exact resume needs, checksummed,
and read without running any code.

The file is ``MAGIC``, the sha256 of the payload in hex, a newline, then a ``torch.save`` payload that holds only
tensors and plain data (dicts, lists, tuples, str, int, float, bool, None): weights, optimizer and scheduler state,
the loader position, the RNG states (numpy's as a tensor, see :func:`rng_state`), the config as a dict. Loading
verifies the hash (a flipped or truncated byte is refused) and unpickles with ``torch.load(weights_only=True)``,
PyTorch's restricted unpickler, which builds tensors and those plain types and refuses every other global, so a
hostile file with a valid header cannot run code (``os.system`` in a pickle is a refused global, not a call).
Why not safetensors for checkpoints too: an exact resume needs the optimizer's nested state and the RNG tuples,
which safetensors (a flat name -> tensor map) cannot hold without a second, hand-written format beside it; the
shareable artefact, the encoder, is exported as safetensors + JSON (``train.export``).

Checkpoints of the first release hold numpy's RNG key array and numpy string scalars (the loader's scene tokens);
they are read with the numpy globals that rebuild an array or a scalar from its dtype and bytes
(``NUMPY_DATA_GLOBALS``; no code of the file runs) added to the restricted unpickler, and nothing else.
"""

from __future__ import annotations

import hashlib
import io
import pickle
import random
from pathlib import Path

import numpy as np
import torch

from visionpad.config import upgrade_dict
from visionpad.io_utils import TORCH_LOAD_ERRORS, atomic_write_bytes, check_torch_archive

MAGIC = b"VISIONPAD-CHECKPOINT-SHA256 "
# what rebuilds numpy data in a pickle: the array type, the dtype and the classes of the dtypes the first release
# stored (uint32 RNG keys, str scene tokens), numpy's reconstructor (an empty array of a dtype and shape; the bytes come
# from the array's own __setstate__) and its scalar constructor (a dtype and its raw bytes). First-release files only.
NUMPY_DATA_GLOBALS = (np.ndarray, np.dtype, type(np.dtype(np.uint32)), type(np.dtype("U1")),
                      np.core.multiarray._reconstruct, np.core.multiarray.scalar)

# Config keys that may differ when resuming (they bound or observe the run, not its maths); raster_backend: torch
# and cpp agree to rounding, gsplat wherever alpha <= 0.99 (tests/render)
RESUMABLE_CHANGES = {"max_steps", "log_every", "preview_every", "ckpt_every", "num_workers", "threads",
                     "nonfinite_patience", "raster_backend", "tensorboard"}


class ResumeError(ValueError):
    pass


def rng_state() -> dict:
    """Every RNG's state as tensors and plain data (``np.random.get_state()``'s key array as an int64 tensor)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {"torch": torch.get_rng_state(),
            "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(gauss)},
            "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    n = s["numpy"]
    if isinstance(n, dict):
        np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                             n["cached_gaussian"]))
    else:  # an older checkpoint's numpy tuple
        np.random.set_state(n)
    random.setstate(s["python"])
    if s.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


PLAIN = (str, int, float, bool, type(None), torch.Tensor, torch.dtype, torch.device, torch.Size)


def plain_problem(obj, where: str = "state") -> str | None:
    """Where ``obj`` holds something other than tensors and plain data (what the restricted loader reads), or None."""
    if isinstance(obj, PLAIN):
        return None
    if isinstance(obj, dict):
        for k, v in obj.items():
            p = plain_problem(k, f"{where} key") or plain_problem(v, f"{where}[{k!r}]")
            if p:
                return p
        return None
    if isinstance(obj, (list, tuple)):
        return next((p for i, v in enumerate(obj) if (p := plain_problem(v, f"{where}[{i}]"))), None)
    return f"{where} is a {type(obj).__module__}.{type(obj).__name__}"


def save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` (tensors and plain data only: checked, so every checkpoint reads back without code)."""
    path = Path(path)
    problem = plain_problem(state)
    if problem:
        raise TypeError(f"checkpoint {path}: {problem}; a checkpoint holds only tensors and plain data")
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    atomic_write_bytes(path, MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


# the most bytes a checkpoint's archive may unpack to: a paper-preset pre-training checkpoint with its optimizer
# state is ~1.5 GB
MAX_CHECKPOINT_BYTES = 8 << 30


def _restricted_load(payload: bytes, path: Path):
    try:
        check_torch_archive(payload, str(path), MAX_CHECKPOINT_BYTES)
    except ValueError as e:
        raise ResumeError(str(e)) from None
    try:
        return torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        try:
            unsafe = torch.serialization.get_unsafe_globals_in_checkpoint(io.BytesIO(payload))
        except TORCH_LOAD_ERRORS:
            raise ResumeError(f"{path}: not a torch archive of tensors and plain data ({str(e)[:160]})") from None
        names = {f"{g.__module__}.{g.__name__}" for g in NUMPY_DATA_GLOBALS}
        if unsafe and set(unsafe) <= names:
            with torch.serialization.safe_globals(list(NUMPY_DATA_GLOBALS)):
                return torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
        what = ", ".join(unsafe) if unsafe else str(e).splitlines()[0][:200]
        raise ResumeError(f"{path}: refused: its pickle needs code that loading never runs ({what}); only tensors "
                          "and plain data are read") from None
    except TORCH_LOAD_ERRORS as e:
        raise ResumeError(f"{path}: not a torch archive of tensors and plain data "
                          f"({(str(e).splitlines() or [type(e).__name__])[0][:160]})") from None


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
        return _restricted_load(payload, path)
    except ResumeError:
        raise
    except Exception as e:  # noqa: BLE001 - a foreign or damaged payload of any kind is one line
        raise ResumeError(f"{path} is not a readable VisionPAD checkpoint ({type(e).__name__}: "
                          f"{str(e).splitlines()[0][:200] if str(e) else ''})") from None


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
