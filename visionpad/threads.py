"""CPU threads of a run: torch's intra-op threads in each rank, DataLoader workers and torchrun ranks on one
machine share the cores, never more threads than cores unless the user asks for it.

OpenMP threads spin while they wait: two processes that each run as many threads as there are cores slow each
other down many times over (a 20-step cpu-tiny pre-training beside a second job: 5 min 45 s with torch's default
threads, 27 s with one). The rule, per machine:

* the cores are those this process may run on (``sched_getaffinity``, capped by a cgroup v2 ``cpu.max`` quota);
* each of the ``LOCAL_WORLD_SIZE`` ranks (torchrun sets it) gets ``cores // ranks``;
* each DataLoader worker runs one thread (torch sets that; ``before_workers`` limits OpenCV) and is taken from
  its rank's share, so the training process keeps ``max(1, share - workers)`` threads;
* an explicit ``--threads N`` (config key ``threads`` of a training run) or ``OMP_NUM_THREADS`` is obeyed, with
  a warning when it oversubscribes the cores.
"""

from __future__ import annotations

import logging
import os

logger = logging.getLogger(__name__)


def available_cores() -> int:
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    try:
        quota, period = open("/sys/fs/cgroup/cpu.max").read().split()[:2]
        if quota != "max":
            n = min(n, max(1, int(int(quota) / int(period))))
    except (OSError, ValueError):
        pass
    return n


def local_ranks() -> int:
    try:
        return max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    except ValueError:
        return 1


def plan(num_workers: int = 0, requested: int | None = None) -> tuple[int, str]:
    """(torch threads for this process, why). See the module docstring for the rule."""
    cores, ranks = available_cores(), local_ranks()
    share = max(1, cores // ranks)
    if requested is not None:
        n, why = requested, "--threads"
    elif os.environ.get("OMP_NUM_THREADS", "").isdigit() and int(os.environ["OMP_NUM_THREADS"]) > 0:
        n, why = int(os.environ["OMP_NUM_THREADS"]), "OMP_NUM_THREADS"
    else:
        return max(1, share - num_workers), (f"{cores} core(s) / {ranks} rank(s) on this machine, "
                                             f"{num_workers} loader worker(s)")
    if ranks * (n + num_workers) > cores:
        logger.warning("%s=%d with %d rank(s) x (%d + %d worker(s)) threads oversubscribes the %d core(s): expect "
                       "every process to slow down", why, n, ranks, n, num_workers, cores)
    return n, why


def configure(num_workers: int = 0, requested: int | None = None) -> int:
    """Set torch's intra-op threads by ``plan`` and log the choice; returns it."""
    import torch

    n, why = plan(num_workers, requested)
    torch.set_num_threads(n)
    logger.info("torch uses %d CPU thread(s) (%s)", n, why)
    return n


def before_workers() -> None:
    """Call in the parent before DataLoader workers fork: OpenCV (JPEG decode, resize) runs one thread from then on,
    in the workers, which inherit it, and in this process, which leaves decoding to them. Set here and not in the
    worker: ``cv2.setNumThreads`` in a forked child waits for the parent's pool threads, which the child does not
    have, and hangs (seen whenever the parent had used OpenCV before the fork)."""
    import cv2

    cv2.setNumThreads(1)


def worker_init(_worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: one torch thread per worker (torch's loop sets it too; kept explicit)."""
    import torch

    torch.set_num_threads(1)
