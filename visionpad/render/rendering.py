"""The rasterizer's public entry: :func:`rasterize` (inputs checked, then the backend chosen by
:mod:`visionpad.render.backends` runs), its output type (:class:`RenderOutput`) and the depth helpers."""

from __future__ import annotations

import torch

from visionpad.precision import full_precision
from visionpad.render import _torch_impl, backends, compiled, gsplat_backend
from visionpad.render.constants import EXPECTED_DEPTH_EPS
from visionpad.render.types import RenderOutput


def expected_depth(depth: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Expected depth sum w z / sum w = depth / max(alpha, EXPECTED_DEPTH_EPS)."""
    return depth / alpha.clamp_min(EXPECTED_DEPTH_EPS)


def covered_depth(expected: torch.Tensor, alpha: torch.Tensor, min_alpha: float) -> torch.Tensor:
    """``expected`` depth where the render covers a pixel (alpha > ``min_alpha``), 0 (= no depth) elsewhere.
    Each use names its threshold: evaluation counts any coverage, pictures only clear coverage."""
    return torch.where(alpha > min_alpha, expected, torch.zeros((), dtype=expected.dtype, device=expected.device))


def validate_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, backgrounds):
    """ValueError naming the argument whose shape, dtype or device does not fit (checked before any backend)."""
    lead = means.shape[:-2]
    N = means.shape[-2] if means.dim() >= 2 else -1
    def need(t, name, shape):
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        exp = tuple(lead) + shape
        if t.dim() != len(exp) or any(e != -1 and e != s for e, s in zip(exp, t.shape)):
            raise ValueError(f"{name} must have shape [..., {', '.join(map(str, shape))}] with leading dims "
                             f"{tuple(lead)} (-1 = any), got {tuple(t.shape)}")
    if means.dim() < 2 or means.shape[-1] != 3:
        raise ValueError(f"means must have shape [..., N, 3], got {tuple(means.shape)}")
    need(quats, "quats", (N, 4))
    need(scales, "scales", (N, 3))
    need(opacities, "opacities", (N,))
    need(colors, "colors", (N, -1))
    need(viewmats, "viewmats", (-1, 4, 4))
    V = viewmats.shape[-3]
    need(Ks, "Ks", (V, 3, 3))
    if backgrounds is not None:
        need(backgrounds, "backgrounds", (V, colors.shape[-1]))
    tensors = {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "colors": colors,
               "viewmats": viewmats, "Ks": Ks}
    for name, t in tensors.items():
        if not t.is_floating_point():
            raise ValueError(f"{name} must be floating point, got {t.dtype}")
        if t.dtype != means.dtype:
            raise ValueError(f"{name} has dtype {t.dtype}, means has {means.dtype}: use one dtype")
        if t.device != means.device:
            raise ValueError(f"{name} is on {t.device}, means on {means.device}: use one device")
    if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
        raise ValueError(f"width and height must be positive ints, got {width!r}, {height!r}")



@full_precision
def rasterize(means: torch.Tensor,      # [..., N, 3] world frame
              quats: torch.Tensor,      # [..., N, 4] (w, x, y, z), need not be normalised
              scales: torch.Tensor,     # [..., N, 3] standard deviations along the local axes
              opacities: torch.Tensor,  # [..., N]
              colors: torch.Tensor,     # [..., N, D]
              viewmats: torch.Tensor,   # [..., V, 4, 4] world -> camera (T_cam_world)
              Ks: torch.Tensor,         # [..., V, 3, 3]
              width: int, height: int,
              near: float = 0.01, far: float = 1e10,
              backgrounds: torch.Tensor | None = None,  # [..., V, D]
              tile_size: int = 8, chunk: int = 32, backend: str = "auto") -> RenderOutput:
    """Render every camera of every scene; differentiable w.r.t. all Gaussian parameters.

    Pixel (i, j) (column i, row j) is sampled at (i + 0.5, j + 0.5) in ``Ks``' coordinates, as
    gsplat does. nuScenes/OpenCV intrinsics treat integer coordinates as pixel centres: convert them
    once with :func:`visionpad.geometry.camera.K_opencv_to_raster` where cameras are built.

    Semantics (constants in :mod:`visionpad.render.constants`): Gaussians with opacity below one 8-bit
    level are skipped (invisible), and so are Gaussians with a non-finite parameter or a scale or colour
    of SANE_LIMIT or more (they get zero gradient instead of spreading NaN); pairs with camera z <= near
    or >= far are culled; EWA projection with a 0.3 px^2 low-pass; alpha = min(MAX_ALPHA, o exp(-sigma)); alpha < 1/255 skipped;
    front-to-back over a stable depth sort (ties by Gaussian index); a ray stops before the
    Gaussian that would bring its transmittance to <= 1e-4.

    ``depth`` is the accumulated camera-z depth sum_i w_i z_i (the paper's), *not* divided by
    alpha: use :func:`expected_depth` (depth / max(alpha, 1e-10)) for the expected depth.
    ``color`` includes ``backgrounds * (1 - alpha)`` when backgrounds are given. ``counts`` says what
    the call did (:class:`RenderCounts`).

    ``backend``: ``"auto"`` (the compiled CPU path on CPU when it builds, gsplat on CUDA when installed, else
    PyTorch), ``"torch"`` (:mod:`visionpad.render._torch_impl`, the definition), ``"cpp"``
    (:mod:`visionpad.render.compiled`) or ``"gsplat"`` (:mod:`visionpad.render.gsplat_backend`; its alpha clamp
    is 0.999): see :mod:`visionpad.render.backends`.
    """
    validate_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, backgrounds)
    chosen = backends.resolve(backend, means.device, means.dtype)
    if chosen == "gsplat":
        return gsplat_backend.rasterize_gsplat(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                                               near, far, backgrounds, tile_size)
    stages = compiled.STAGES if chosen == "cpp" else _torch_impl.TORCH_STAGES
    return _torch_impl.run_stages(stages, means, quats, scales, opacities, colors, viewmats, Ks, width, height, near,
                                  far, backgrounds, tile_size, chunk)
