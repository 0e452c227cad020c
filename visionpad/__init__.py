"""VisionPAD toolkit: nuScenes -> Arrow shards -> self-supervised 3D Gaussian pre-training.

Conventions (written once, followed everywhere) are in :mod:`visionpad.conventions`.
"""

__version__ = "0.1.0"  # the one version: pyproject.toml reads it, `visionpad --version` prints it, CHANGELOG.md names it
