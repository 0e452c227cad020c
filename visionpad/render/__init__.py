"""Differentiable software 3D Gaussian splatting in pure PyTorch (CPU and CUDA, no compiled ops)."""

from visionpad.render.rasterize import RenderOutput, covered_depth, expected_depth, rasterize

__all__ = ["RenderOutput", "covered_depth", "expected_depth", "rasterize"]
