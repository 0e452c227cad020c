"""nuScenes (through the real nuscenes-devkit) -> Arrow IPC shards. Entry point: :func:`run_prep`."""

from visionpad.prep.errors import PrepError
from visionpad.prep.run import PrepOptions, run_prep

__all__ = ["PrepError", "PrepOptions", "run_prep"]
