"""``visionpad view``: a Rerun recording of a scene of a shard folder (cameras with their pinholes, LiDAR, boxes,
ego trajectory, map layers over time), and with a pre-training checkpoint what the model makes of it (renders,
Gaussians, velocity). Rerun (``rerun-sdk``, the optional extra ``view``) is imported only here."""

from .recording import ViewOptions, write_view

__all__ = ["ViewOptions", "write_view"]
