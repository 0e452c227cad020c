"""Streaming adjacent-frame samples from VisionPAD shards (see :class:`AdjacentFrameDataset`); per-task extras in
:mod:`visionpad.datasets.fields`."""

from .adjacent import AdjacentFrameDataset, ResumeMismatch
from .augment import AugmentConfig
from .collate import collate
from .fields import Boxes, LidarDepth, LidarPoints, MapLayers, Occupancy
from .loader import StreamingLoader

__all__ = ["AdjacentFrameDataset", "AugmentConfig", "Boxes", "LidarDepth", "LidarPoints", "MapLayers", "Occupancy",
           "ResumeMismatch", "StreamingLoader", "collate"]
