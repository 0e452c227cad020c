"""Differentiable software 3D Gaussian splatting: pure PyTorch (CPU and CUDA), with an optional compiled CPU compositor."""

from visionpad.render.rasterize import RenderOutput, covered_depth, expected_depth, rasterize

__all__ = ["RenderOutput", "covered_depth", "expected_depth", "rasterize"]
