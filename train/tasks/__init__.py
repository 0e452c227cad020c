"""The task registry: every folder of this package is one task, named by its folder (the value of config key
``task``), and declares itself once in its own ``TASK`` (a :class:`~.base.Task` subclass). The config's check of
``task``, the CLI's choices and help, the model builder, validation during training and the data-efficiency
experiment all read this registry; nothing else lists the tasks.

Listing the names imports nothing (``visionpad --help`` stays free of torch): a task is imported when it is used.
``pretrain`` is the self-supervised task with its own command; every other task is a downstream task that
``visionpad finetune`` trains and ``visionpad evaluate --task NAME`` scores. Adding a task: docs/adding-a-task.md.
"""

from __future__ import annotations

import importlib
import pkgutil

PRETRAIN = "pretrain"


class UnknownTask(ValueError):
    """A task name that no folder of the registry declares (a ConfigError subclass is raised for config values)."""


def task_names() -> tuple[str, ...]:
    """Every registered task: ``pretrain`` first, then the downstream tasks in alphabetical order."""
    found = sorted(m.name for m in pkgutil.iter_modules(__path__) if m.ispkg)
    return tuple(sorted(found, key=lambda n: (n != PRETRAIN, n)))


def finetune_task_names() -> tuple[str, ...]:
    """The downstream tasks (every task but ``pretrain``): ``visionpad finetune --task`` and ``evaluate --task``."""
    return tuple(n for n in task_names() if n != PRETRAIN)


def get_task(name: str):
    """The Task class of ``name``; a ConfigError naming the registered tasks for any other name."""
    if name not in task_names():
        from visionpad.config import ConfigError

        raise ConfigError(f"config key 'task' must be one of {', '.join(task_names())}, got {name!r}")
    cls = importlib.import_module(f"{__name__}.{name}").TASK
    if cls.name != name:
        raise UnknownTask(f"{__name__}.{name}: its TASK is named {cls.name!r}, not its folder's name {name!r}")
    return cls


def check_config(cfg) -> None:
    """The task's own checks of a config (its keys' ranges that need its package), after ``config.validate``."""
    get_task(cfg.task).check_config(cfg)


def fresh_model(cfg):
    """The model of ``cfg.task``, freshly initialised (weights from torch's current seed; no ``init`` loaded)."""
    return get_task(cfg.task).model(cfg)


__all__ = ["PRETRAIN", "check_config", "finetune_task_names", "fresh_model", "get_task", "task_names"]
