"""Differentiable software 3D Gaussian splatting: pure PyTorch (CPU, CUDA), an optional compiled CPU path, gsplat on
CUDA. The public entry is :func:`rasterize` (``rendering.py``); one module per backend (``_torch_impl``, the
reference stages; ``compiled``; ``gsplat_backend``); ``reference`` is the brute-force oracle."""

from visionpad.render.rendering import covered_depth, expected_depth, rasterize
from visionpad.render.types import RenderCounts, RenderOutput

__all__ = ["RenderCounts", "RenderOutput", "covered_depth", "expected_depth", "rasterize"]
