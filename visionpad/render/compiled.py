"""The compiled CPU rasterizer (``csrc/``): stage 1 (projection, with its backward) and stage 2 (tile binning)
in ``project.cpp``, stage 3 (compositing) as one loop per pixel in ``composite.cpp``. Built at first use with
``torch.utils.cpp_extension`` (the system C++ compiler and ninja; ~1 min on 2 cores) and kept per torch version
and source hash in ``$VISIONPAD_EXT_CACHE`` (default ``~/.cache/visionpad/extensions``). Never required:
installing the package needs no compiler, and where none is present (or the build fails) the PyTorch path runs
after a one-line notice.

``backend="cpp"`` of :func:`visionpad.render.rasterize` (and ``"auto"`` on CPU where it builds: see
:mod:`visionpad.render.backends`): :data:`STAGES`, stages 1-3 with the PyTorch stages' signatures
(:class:`visionpad.render._torch_impl.Stages`). Gradients with respect to the cameras (viewmats, Ks) are the
PyTorch projection's: where they are asked for, stage 1 runs in PyTorch.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
from pathlib import Path

import torch

from visionpad.render import _torch_impl
from visionpad.io_utils import private_dir
from visionpad.render.constants import (ALPHA_THRESHOLD, EPS2D, FOV_CLAMP_MARGIN, MAX_ALPHA, QUAT_NORM_EPS,
                                        TRANSMITTANCE_THRESHOLD)
from visionpad.render.culling import usable_gaussians
from visionpad.render.types import Projected, Tiles

logger = logging.getLogger(__name__)
SOURCES = tuple(Path(__file__).with_name("csrc") / f for f in ("bindings.cpp", "project.cpp", "composite.cpp"))
_LOCK = threading.Lock()
_STATE: dict = {}  # "ext": the loaded module or None, "why": the reason it is not available


def _build_dir() -> Path:
    base = Path(os.environ.get("VISIONPAD_EXT_CACHE", Path.home() / ".cache" / "visionpad" / "extensions"))
    tag = hashlib.sha256(b"".join(p.read_bytes() for p in SOURCES) + torch.__version__.encode()).hexdigest()[:12]
    return base / f"raster-torch{torch.__version__.replace('+', '_')}-{tag}"


def extension():
    """The compiled module, built or loaded once per process; None when it cannot be (reason logged once)."""
    with _LOCK:
        if "ext" in _STATE:
            return _STATE["ext"]
        try:
            from torch.utils import cpp_extension

            d = _build_dir()
            private_dir(d.parent, "compiled-extension cache")  # a planted library there would be loaded
            private_dir(d, "compiled-extension cache")
            import platform

            # glibc's vector math library (libmvec) for exp on x86-64 Linux; elsewhere the scalar exp is used
            mvec = ["-lmvec"] if platform.system() == "Linux" and platform.machine() == "x86_64" and \
                platform.libc_ver()[0] == "glibc" else []
            _STATE["ext"] = cpp_extension.load(
                name="visionpad_raster", sources=[str(p) for p in SOURCES], build_directory=str(d),
                extra_cflags=["-O3", "-fopenmp"], extra_ldflags=["-fopenmp", *mvec], verbose=False)
            logger.info("rasterizer: compiled CPU rasterizer loaded (%s)", d)
        except Exception as e:  # noqa: BLE001 - no compiler, no ninja, a failed build: fall back, say why once
            last_line = (str(e).strip().splitlines() or [""])[-1][:200]  # a compiler's error ends with the reason
            _STATE["ext"] = None
            _STATE["why"] = f"{type(e).__name__}: {last_line}"
            logger.warning("rasterizer: compiled CPU rasterizer unavailable (%s); using the PyTorch one",
                           _STATE["why"])
        return _STATE["ext"]


def unavailable_reason() -> str | None:
    """Why the extension could not be built or loaded (None when it was, or was not tried yet)."""
    return _STATE.get("why")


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


def composite_tiles(pr: Projected, tl: Tiles, tile_size: int, chunk: int = 0):
    """Stage 3 compiled: the same (acc [tiles, P, D+1], T [tiles, P], evaluated pairs) as
    :func:`visionpad.render._torch_impl.composite_tiles`; ``evaluated`` counts the pairs each pixel visited
    before it stopped (the PyTorch path counts the padded chunks it evaluated). ``chunk`` is unused: each pixel
    walks its whole list."""
    if tl.active.numel() == 0:  # nothing visible: no graph, exactly as the PyTorch compositor
        F = pr.feat.shape[-1]
        z = pr.m2d.new_zeros(0, tile_size * tile_size)
        return z.new_zeros(0, tile_size * tile_size, F), z, 0
    ox = (tl.active % tl.tiles_x) * tile_size
    oy = ((tl.active // tl.tiles_x) % tl.tiles_y) * tile_size
    acc, T, evaluated = _CompositeTiles.apply(pr.m2d, pr.conic, pr.opac, pr.feat, tl.pairs, tl.starts, tl.counts,
                                              ox, oy, tile_size)
    return acc, T, int(evaluated.item())


class _ProjectPairs(torch.autograd.Function):
    """Stage 1's pairs of the usable Gaussians: means [G,3], quats [G,4], scales [G,3], scene [G] (int64) and the
    cameras viewmats [B,V,4,4], Ks [B,V,3,3] -> (gauss [M], view [M], m2d [M,2], cov2d [M,2,2], conic [M,3],
    z [M]); differentiable in means, quats and scales through m2d, conic and z."""

    @staticmethod
    def forward(ctx, means, quats, scales, scene, viewmats, Ks, width, height, near, far):
        args = [t.contiguous() for t in (means, quats, scales, scene, viewmats, Ks)]
        gauss, view, start, m2d, cov2d, conic, z = extension().project_forward(
            *args, width, height, near, far, EPS2D, FOV_CLAMP_MARGIN, QUAT_NORM_EPS)
        ctx.save_for_backward(*args, start, view)
        ctx.size = (width, height)
        ctx.mark_non_differentiable(gauss, view, cov2d)
        return gauss, view, m2d, cov2d, conic, z

    @staticmethod
    def backward(ctx, _g_gauss, _g_view, g_m2d, _g_cov2d, g_conic, g_z):
        means, quats, scales, scene, viewmats, Ks, start, view = ctx.saved_tensors
        M = view.numel()
        grads = [torch.zeros(M, *s, dtype=means.dtype) if g is None else g.contiguous()
                 for g, s in ((g_m2d, (2,)), (g_conic, (3,)), (g_z, ()))]
        d_means, d_quats, d_scales = extension().project_backward(
            means, quats, scales, scene, viewmats, Ks, start, view, *ctx.size, EPS2D, FOV_CLAMP_MARGIN,
            QUAT_NORM_EPS, *grads)
        return d_means, d_quats, d_scales, None, None, None, None, None, None, None


def project_pairs(means, quats, scales, scene, viewmats, Ks, width: int, height: int, near: float, far: float):
    """The compiled pairs (see :class:`_ProjectPairs`); they come Gaussian-major, cameras in order, as in
    :func:`visionpad.render._torch_impl.project`."""
    return _ProjectPairs.apply(means, quats, scales, scene, viewmats, Ks, width, height, float(near), float(far))


def project(means, quats, scales, opac, colors, viewmats, Ks, width: int, height: int, near: float,
            far: float) -> Projected:
    """Stage 1 compiled, with :func:`visionpad.render._torch_impl.project`'s arguments and result; where camera
    gradients are asked for, that PyTorch projection runs instead (the compiled backward has none)."""
    if torch.is_grad_enabled() and (viewmats.requires_grad or Ks.requires_grad):
        return _torch_impl.project(means, quats, scales, opac, colors, viewmats, Ks, width, height, near, far)
    b_idx, n_idx = torch.nonzero(usable_gaussians(means, quats, scales, opac, colors), as_tuple=True)
    pg, pv, m2d, cov2d, conic, z = project_pairs(means[b_idx, n_idx], quats[b_idx, n_idx], scales[b_idx, n_idx],
                                                 b_idx, viewmats, Ks, width, height, near, far)
    pb, pn = b_idx[pg], n_idx[pg]
    return Projected(pb, pv, m2d, cov2d, conic, opac[pb, pn], torch.cat([colors[pb, pn], z[:, None]], -1),
                     b_idx.numel())


@torch.no_grad()
def bin_to_tiles(pr: Projected, width: int, height: int, tile_size: int, n_views: int) -> Tiles:
    """Stage 2 compiled: the lists of :func:`visionpad.render._torch_impl.bin_to_tiles`, entry for entry."""
    tiles_x, tiles_y = -(-width // tile_size), -(-height // tile_size)
    n_scenes = int(pr.b.max()) + 1 if pr.b.numel() else 1
    n_tiles = n_scenes * n_views * tiles_y * tiles_x
    pairs, active, counts, starts, visible = extension().bin_forward(
        *(t.detach().contiguous() for t in (pr.m2d, pr.cov2d, pr.opac, pr.feat[:, -1], pr.b, pr.v)), width, height,
        tile_size, n_views, n_tiles, ALPHA_THRESHOLD)
    return Tiles(pairs, active, counts, starts, tiles_x, tiles_y, int(visible.item()))


STAGES = _torch_impl.Stages(project, bin_to_tiles, composite_tiles)
