"""The VisionPAD shard format, shared by the writer (``visionpad.prep``) and every reader (``visionpad.datasets``,
evaluation, ``visionpad shards``): the Arrow schema (``schema``), the typed ``index.json`` (``index``), where
shards live (``store``: a folder or ``s3://``), verification (``verify``), splits (``splits``) and errors."""

from visionpad.shards.errors import ShardError, SplitError
from visionpad.shards.index import ShardIndex, read_index

__all__ = ["ShardError", "ShardIndex", "SplitError", "read_index"]
