"""Streaming adjacent-frame samples from VisionPAD shards (see :class:`AdjacentFrameDataset`)."""

from visionpad.datasets.adjacent import AdjacentFrameDataset, ResumeMismatch
from visionpad.datasets.augment import AugmentConfig
from visionpad.datasets.collate import collate
from visionpad.datasets.loader import StreamingLoader

__all__ = ["AdjacentFrameDataset", "AugmentConfig", "ResumeMismatch", "StreamingLoader", "collate"]
