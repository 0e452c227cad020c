"""The training tasks on the shared recipe, by the name of config key ``task``."""

from visionpad.config import TASKS as TASK_NAMES

from .base import FinetuneTask, Task
from .detection import DetectionTask
from .map import MapTask
from .occupancy import OccupancyTask
from .pretrain import PretrainTask

TASKS = {t.name: t for t in (PretrainTask, DetectionTask, OccupancyTask, MapTask)}
assert tuple(TASKS) == TASK_NAMES, "config.TASKS names every task class here, in order"
FINETUNE_TASKS = tuple(n for n, t in TASKS.items() if issubclass(t, FinetuneTask))

__all__ = ["DetectionTask", "FINETUNE_TASKS", "FinetuneTask", "MapTask", "OccupancyTask", "PretrainTask", "TASKS",
           "Task"]
