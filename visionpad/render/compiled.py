"""The compiled CPU compositor (``csrc/composite.cpp``): stage 3 of the rasterizer as one loop per pixel, built
at first use with ``torch.utils.cpp_extension`` (the system C++ compiler and ninja; ~40 s on 2 cores) and kept
per torch version and source hash in ``$VISIONPAD_EXT_CACHE`` (default ``~/.cache/visionpad/extensions``). Never
required: installing the package needs no compiler, and where none is present (or the build fails) the PyTorch
compositor runs after a one-line notice.

``backend`` of :func:`visionpad.render.rasterize`: ``"auto"`` (this compositor on CPU when it builds, else the
PyTorch one), ``"torch"`` (always the PyTorch one, the definition the tests hold every backend to) or ``"cpp"``
(this one, an error when it cannot be built). ``VISIONPAD_RASTER_BACKEND`` overrides ``"auto"``.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
from pathlib import Path

import torch

from visionpad.render.constants import ALPHA_THRESHOLD, MAX_ALPHA, TRANSMITTANCE_THRESHOLD

logger = logging.getLogger(__name__)
SOURCE = Path(__file__).with_name("csrc") / "composite.cpp"
BACKENDS = ("auto", "torch", "cpp")
_LOCK = threading.Lock()
_STATE: dict = {}  # "ext": the loaded module or None, "why": the reason it is not available


class BackendUnavailable(RuntimeError):
    pass


def _build_dir() -> Path:
    base = Path(os.environ.get("VISIONPAD_EXT_CACHE", Path.home() / ".cache" / "visionpad" / "extensions"))
    tag = hashlib.sha256(SOURCE.read_bytes() + torch.__version__.encode()).hexdigest()[:12]
    return base / f"composite-torch{torch.__version__.replace('+', '_')}-{tag}"


def extension():
    """The compiled module, built or loaded once per process; None when it cannot be (reason logged once)."""
    with _LOCK:
        if "ext" in _STATE:
            return _STATE["ext"]
        try:
            from torch.utils import cpp_extension

            d = _build_dir()
            d.mkdir(parents=True, exist_ok=True)
            import platform

            # glibc's vector math library (libmvec) for exp on x86-64 Linux; elsewhere the scalar exp is used
            mvec = ["-lmvec"] if platform.system() == "Linux" and platform.machine() == "x86_64" and \
                platform.libc_ver()[0] == "glibc" else []
            _STATE["ext"] = cpp_extension.load(
                name="visionpad_composite", sources=[str(SOURCE)], build_directory=str(d),
                extra_cflags=["-O3", "-fopenmp"], extra_ldflags=["-fopenmp", *mvec], verbose=False)
            logger.info("rasterizer: compiled CPU compositor loaded (%s)", d)
        except Exception as e:  # noqa: BLE001 - no compiler, no ninja, a failed build: fall back, say why once
            last_line = (str(e).strip().splitlines() or [""])[-1][:200]  # a compiler's error ends with the reason
            _STATE["ext"] = None
            _STATE["why"] = f"{type(e).__name__}: {last_line}"
            logger.warning("rasterizer: compiled CPU compositor unavailable (%s); using the PyTorch compositor",
                           _STATE["why"])
        return _STATE["ext"]


def resolve(backend: str, device: torch.device) -> str:
    """The backend a call runs with: 'torch' or 'cpp'."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        backend = os.environ.get("VISIONPAD_RASTER_BACKEND", "auto")
        if backend not in BACKENDS:
            raise ValueError(f"VISIONPAD_RASTER_BACKEND must be one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "cpp" if device.type == "cpu" and extension() is not None else "torch"
    if backend == "cpp":
        if device.type != "cpu":
            raise BackendUnavailable(f"backend 'cpp' runs on CPU tensors only, got {device}")
        if extension() is None:
            raise BackendUnavailable(f"backend 'cpp' is unavailable: {_STATE.get('why')}")
    return backend


class _CompositeTiles(torch.autograd.Function):
    """Per-pair inputs m2d [M,2], conic [M,3], opac [M], feat [M,F]; the tile lists (entries -> pairs, per
    active tile its start, count and pixel origin). Returns (acc [nt,P,F], T [nt,P], evaluated pairs)."""

    @staticmethod
    def forward(ctx, m2d, conic, opac, feat, pairs, starts, counts, ox, oy, tile_size):
        ext = extension()
        args = [t.contiguous() for t in (m2d, conic, opac, feat)]
        idx = [t.contiguous() for t in (pairs, starts, counts, ox, oy)]
        acc, T, last, evaluated = ext.composite_forward(*args, *idx, tile_size, ALPHA_THRESHOLD, MAX_ALPHA,
                                                        TRANSMITTANCE_THRESHOLD)
        ctx.save_for_backward(*args, idx[0], idx[1], idx[3], idx[4], T, last)
        ctx.tile_size = tile_size
        ctx.mark_non_differentiable(evaluated)
        return acc, T, evaluated

    @staticmethod
    def backward(ctx, g_acc, g_T, _g_eval):
        m2d, conic, opac, feat, pairs, starts, ox, oy, T, last = ctx.saved_tensors
        if g_acc is None:
            g_acc = torch.zeros(*T.shape, feat.shape[-1], dtype=feat.dtype)
        if g_T is None:
            g_T = torch.zeros_like(T)
        d = extension().composite_backward(m2d, conic, opac, feat, pairs, starts, ox, oy, ctx.tile_size,
                                           ALPHA_THRESHOLD, MAX_ALPHA, TRANSMITTANCE_THRESHOLD, T, last,
                                           g_acc.contiguous(), g_T.contiguous())
        # per list entry -> per pair (a pair is listed once in every tile it touches)
        grads = [torch.zeros_like(x).index_add_(0, pairs, de) for x, de in zip((m2d, conic, opac, feat), d)]
        return (*grads, None, None, None, None, None, None)


def composite_tiles_compiled(pr, tl, tile_size: int):
    """Stage 3 with the compiled compositor: the same (acc [tiles, P, D+1], T [tiles, P], evaluated pairs) as
    :func:`visionpad.render.rasterize.composite_tiles`; ``evaluated`` counts the pairs each pixel visited
    before it stopped (the PyTorch path counts the padded chunks it evaluated)."""
    if tl.active.numel() == 0:  # nothing visible: no graph, exactly as the PyTorch compositor
        F = pr.feat.shape[-1]
        z = pr.m2d.new_zeros(0, tile_size * tile_size)
        return z.new_zeros(0, tile_size * tile_size, F), z, 0
    ox = (tl.active % tl.tiles_x) * tile_size
    oy = ((tl.active // tl.tiles_x) % tl.tiles_y) * tile_size
    acc, T, evaluated = _CompositeTiles.apply(pr.m2d, pr.conic, pr.opac, pr.feat, tl.pairs, tl.starts, tl.counts,
                                              ox, oy, tile_size)
    return acc, T, int(evaluated.item())
