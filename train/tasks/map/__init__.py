"""BEV map segmentation: map layers of the labelled key frames on a canvas, a BEV head, BEVFusion's and UniAD's
protocols."""

from .task import MapTask as TASK

__all__ = ["TASK"]
