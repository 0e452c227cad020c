"""nuScenes (through the real nuscenes-devkit) -> Arrow IPC shards. Entry point: :func:`run_prep`."""

from .errors import PrepError
from .run import PrepOptions, run_prep

__all__ = ["PrepError", "PrepOptions", "run_prep"]
