"""The VisionPAD model: backbone -> view transform -> volume -> Gaussians -> renders (+ velocity warp)."""

from visionpad.model.visionpad import VisionPAD

__all__ = ["VisionPAD"]
