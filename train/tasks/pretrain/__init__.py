"""Self-supervised pre-training: the renders of the current and adjacent frames and their losses; rendered depth
against LiDAR as its evaluation."""

from .task import PretrainTask as TASK

__all__ = ["TASK"]
