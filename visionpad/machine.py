"""One line naming the machine a figure was measured on (reports and benchmark results carry it)."""

from __future__ import annotations

import os
import platform


def machine_description() -> str:
    import torch

    try:
        cpu = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}"
