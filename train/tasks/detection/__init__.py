"""Detection: boxes of the labelled key frames, a BEV CenterPoint head, the devkit's DetectionEval."""

from .task import DetectionTask as TASK

__all__ = ["TASK"]
