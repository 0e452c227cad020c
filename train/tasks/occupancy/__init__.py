"""Semantic occupancy: Occ3D labels of the labelled key frames, a per-voxel head, the Occ3D protocol."""

from .task import OccupancyTask as TASK

__all__ = ["TASK"]
