"""Differentiable software 3D Gaussian splatting: pure PyTorch (CPU, CUDA), an optional compiled CPU path, gsplat on CUDA."""

from visionpad.render.rasterize import RenderOutput, covered_depth, expected_depth, rasterize

__all__ = ["RenderOutput", "covered_depth", "expected_depth", "rasterize"]
