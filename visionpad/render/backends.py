"""Which implementation of the rasterizer a call runs (``backend`` of :func:`visionpad.render.rasterize`).

- ``"torch"``: the pure-PyTorch stages (``_torch_impl.py``), CPU and CUDA: the definition every other backend is
  tested against (``tests/render``).
- ``"cpp"``: the compiled CPU path (:mod:`visionpad.render.compiled`), CPU tensors; built at first use.
- ``"gsplat"``: gsplat's CUDA kernels (:mod:`visionpad.render.gsplat_backend`), CUDA tensors; ``pip install
  visionpad[gsplat]``.
- ``"auto"`` (default): ``cpp`` on CPU when it builds, ``gsplat`` on CUDA when it is installed, else ``torch``.
  ``VISIONPAD_RASTER_BACKEND`` overrides ``"auto"`` (e.g. ``torch`` to run the definition everywhere).
"""

from __future__ import annotations

import logging
import os

import torch

from visionpad.render import compiled, gsplat_backend
from visionpad.render.constants import BACKENDS

logger = logging.getLogger(__name__)
_NOTICED: set = set()


class BackendUnavailable(RuntimeError):
    pass


def resolve(backend: str, device: torch.device, dtype: torch.dtype = torch.float32) -> str:
    """The backend a call on tensors of ``device`` and ``dtype`` runs with: 'torch', 'cpp' or 'gsplat' (float32
    only: gsplat's kernels are single precision)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        backend = os.environ.get("VISIONPAD_RASTER_BACKEND", "auto")
        if backend not in BACKENDS:
            raise ValueError(f"VISIONPAD_RASTER_BACKEND must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        if device.type == "cpu":
            return "cpp" if compiled.extension() is not None else "torch"
        if device.type == "cuda" and dtype == torch.float32:
            if gsplat_backend.available():
                return "gsplat"
            if "gsplat" not in _NOTICED:
                _NOTICED.add("gsplat")
                logger.warning("rasterizer: gsplat is not installed (pip install visionpad[gsplat]); "
                               "using the PyTorch rasterizer on CUDA")
        return "torch"
    if backend == "cpp":
        if device.type != "cpu":
            raise BackendUnavailable(f"backend 'cpp' runs on CPU tensors only, got {device}")
        if compiled.extension() is None:
            raise BackendUnavailable(f"backend 'cpp' is unavailable: {compiled.unavailable_reason()}")
    if backend == "gsplat":
        if device.type != "cuda":
            raise BackendUnavailable(f"backend 'gsplat' runs on CUDA tensors only, got {device}")
        if dtype != torch.float32:
            raise BackendUnavailable(f"backend 'gsplat' runs in float32 only, got {dtype}")
        if not gsplat_backend.available():
            raise BackendUnavailable("backend 'gsplat' needs the gsplat package: pip install visionpad[gsplat]")
    return backend
