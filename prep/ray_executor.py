"""Prep's shards as Ray tasks (``visionpad prep --executor ray``): Ray is the engine that spreads Python work over
machines, so nothing here schedules, retries or moves data itself. Each task runs the same ``write_shard`` as the
local pool on one job (whole scenes -> one shard), so the bytes, and the hashes, are those of a local prep; the
driver writes each ``.done.json`` as results arrive and ``index.json`` last, as local prep does, so a re-run resumes
the same way. A task whose worker process dies (a node lost, an OOM kill) is re-run by Ray up to ``RAY_TASK_RETRIES``
times; an error inside the task (bad input) is not retried and ends prep with its own one-line message.

Where the shards go: with a local ``--out`` every task writes into it, so on several machines it must be a folder
every node sees (a shared file system). With an object-store ``--out`` (``s3://``) nothing is shared: each task
writes its shard into a temporary folder of its own node, uploads the two tables to the store itself and returns
the shard's records (:func:`writing_to_store`); the driver keeps only the done-records, and publishes them and
``index.json`` last, after every table is on the store."""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

from .errors import PrepError

logger = logging.getLogger(__name__)

RAY_TASK_RETRIES = 3   # re-runs of a task whose worker died (Ray's max_retries: system failures only)


def run_on_ray(jobs, write, address: str | None = None, per_cpu: int = 2):
    """Yield ``write(job)`` of every job of the iterable ``jobs`` as its Ray task finishes (completion order). At
    most ``per_cpu`` tasks per CPU of the cluster are submitted at a time (counted again as tasks finish, so nodes
    that join are used), and a job is drawn from ``jobs`` only then: its arguments are not all in the object store
    and in the driver at once."""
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
    logger.info("prep on Ray: cluster resources %s", ray.cluster_resources())
    task = ray.remote(num_cpus=1, max_retries=RAY_TASK_RETRIES)(write)
    jobs, pending = iter(jobs), []

    def fill():
        room = per_cpu * max(1, int(ray.cluster_resources().get("CPU", 1))) - len(pending)
        for _ in range(room):
            job = next(jobs, None)
            if job is None:
                break
            pending.append(task.remote(job))

    try:
        fill()
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                res = ray.get(done[0])
            except ray.exceptions.RayTaskError as e:  # the task's own exception, re-raised as itself
                cause = e.cause if isinstance(e.cause, BaseException) else None
                if isinstance(cause, PrepError):
                    raise cause from None
                raise PrepError(f"a shard task failed: {cause!r}" if cause else f"a shard task failed: {e}") from None
            except ray.exceptions.WorkerCrashedError as e:
                raise PrepError(f"a shard task's worker died {RAY_TASK_RETRIES + 1} times: {e}") from None
            fill()
            yield res
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


def writing_to_store(write, uri: str):
    """``write`` as a task that needs no shared folder: the shard is written in a temporary folder of the node the
    task runs on, its tables uploaded to ``uri`` (an object store; credentials and endpoint from the node's own
    AWS_* variables), the folder removed; returns ``write``'s records. A task re-run after its
    node died writes and uploads the same bytes again (the objects are replaced whole)."""

    def task(job: dict) -> dict:
        from visionpad.shards import store

        tmp = Path(tempfile.mkdtemp(prefix=f"visionpad-{job['name']}-"))
        try:
            res = write({**job, "out": str(tmp)})
            fs, root, _ = store.filesystem(uri)
            for f in res["files"].values():
                store.upload_file(fs, tmp / f["file"], f"{root}/{f['file']}")
            return res
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    return task

