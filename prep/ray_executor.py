"""Prep's shards as Ray tasks (``visionpad prep --executor ray``): Ray is the engine that spreads Python work over
machines, so nothing here schedules, retries or moves data itself. Each task runs the same ``write_shard`` as the
local pool on one job (whole scenes -> one shard), so the bytes, and the hashes, are those of a local prep; the
driver writes each ``.done.json`` as results arrive and ``index.json`` last, as local prep does, so a re-run resumes
the same way. A task whose worker process dies (a node lost, an OOM kill) is re-run by Ray up to ``RAY_TASK_RETRIES``
times; an error inside the task (bad input) is not retried and ends prep with its own one-line message.

Where the shards go: every task writes into prep's output folder, so on several machines that folder must be one
every node sees (a shared file system as ``--out``, or ``--staging`` on one for an ``s3://`` output, which the driver
uploads after the last shard)."""

from __future__ import annotations

import logging

from .errors import PrepError

logger = logging.getLogger(__name__)

RAY_TASK_RETRIES = 3   # re-runs of a task whose worker died (Ray's max_retries: system failures only)


def run_on_ray(jobs: list, write, address: str | None = None):
    """Yield ``write(job)`` of every job as its Ray task finishes (completion order)."""
    try:
        import ray
    except ImportError:
        raise PrepError("--executor ray needs Ray: pip install 'visionpad[ray]'") from None
    started = not ray.is_initialized()
    if started:
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise PrepError(f"--ray-address {address}: cannot connect to a Ray cluster ({e})") from None
    logger.info("prep on Ray: %d shard task(s), cluster resources %s", len(jobs), ray.cluster_resources())
    task = ray.remote(num_cpus=1, max_retries=RAY_TASK_RETRIES)(write)
    pending = [task.remote(job) for job in jobs]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                yield ray.get(done[0])
            except ray.exceptions.RayTaskError as e:  # the task's own exception, re-raised as itself
                cause = e.cause if isinstance(e.cause, BaseException) else None
                if isinstance(cause, PrepError):
                    raise cause from None
                raise PrepError(f"a shard task failed: {cause!r}" if cause else f"a shard task failed: {e}") from None
            except ray.exceptions.WorkerCrashedError as e:
                raise PrepError(f"a shard task's worker died {RAY_TASK_RETRIES + 1} times: {e}") from None
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
