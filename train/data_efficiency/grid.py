"""The experiment's fine-tunes as independent jobs, and the engines that run them.

A job is a plain dict (picklable, JSON-able): the task, the shard folder, the run folder, the result JSON, the
fine-tune's config and the key of what makes it (:mod:`.keys`). :func:`run_job` runs one where it is called: its
folder is kept only when the same key made it (an interrupted start resumes, another config starts again), the
fine-tune trains, the checkpoint the schedule selects is scored on the eval split, and the result JSON is written
with its key. Engines:

* ``local``: the jobs one after another in this process;
* ``ray``: one Ray task per job (``resources``: the CPUs and GPUs a run asks for), retried on a lost worker; a job
  that is re-run resumes from its folder's last checkpoint, so it finishes as it would have;
* a plan (``--plan FILE``): one command line per missing job for a job array (SLURM or any scheduler), each
  running one job by its tag (``--only TAG``); ``--gather`` builds the report from the finished result JSONs.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

logger = logging.getLogger(__name__)
# a Ray task whose worker died is run again this many times (a run lost with its node resumes from last.pt)
RAY_RETRIES = 3
ATTEMPTS = "attempts.jsonl"


def done(job: dict) -> dict | None:
    """The job's result when its JSON holds one made by its key, else None."""
    p = Path(job["json"])
    try:
        old = json.loads(p.read_text()) if p.exists() else None
    except ValueError:
        return None
    return old if isinstance(old, dict) and old.get("made_by") == job["key"] else None


def run_job(job: dict, stage=None) -> dict:
    """Run one fine-tune job (kept when done; resumed when its folder holds an interrupted start of it)."""
    from visionpad.config import config_from_dict

    from ..finetune import run_finetune
    from ..tasks import get_task
    from .convergence import converge_record
    from .keys import keep_folder_of, keyed_json

    stage = stage or (lambda s: logger.info("%s", s))
    finished = done(job)
    if finished is not None:
        return finished
    task, rd, cfg = get_task(job["task"]), Path(job["folder"]), config_from_dict(job["config"])

    def make() -> dict:
        keep_folder_of(rd, job["key"], stage)
        note_attempt(rd)
        stage(f"finetune {rd.name}")
        t = time.time()
        s = run_finetune(cfg, job["shards"], str(rd), resume=(rd / "checkpoints" / "last.pt").exists(), overwrite=True)
        train_s = time.time() - t
        # converge: the checkpoint the held-out scenes chose; scored on the eval split it never saw
        ck = rd / "checkpoints" / ("best.pt" if job["converge"] else "last.pt")
        r = task.evaluate(ck, job["shards"], job["eval_split"], pictures=2)
        extra = converge_record(job["task"], cfg, job["shards"], rd, s) if job["converge"] else {}
        return {"steps": s["steps"], "train_s": train_s, "cpu_s": s.get("cpu_s"), "threads": s.get("threads"),
                **{k: r[k] for k, _ in task.result_keys},
                "scenes": json.loads((rd / "scenes.json").read_text())["scene_names"], **extra}

    return keyed_json(Path(job["json"]), job["key"], make)


def note_attempt(folder: Path) -> None:
    """FOLDER/attempts.jsonl gains a line per start of the run: which process on which host (a run a lost worker
    left is started again, and the file shows it)."""
    import os
    import socket

    with open(folder / ATTEMPTS, "a") as f:
        f.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}) + "\n")


def attempts(folder: Path) -> list[dict]:
    p = Path(folder) / ATTEMPTS
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()] if p.exists() else []


def run_local(jobs: list[dict], stage=None) -> list[dict]:
    return [run_job(j, stage) for j in jobs]


def _ray_job(job: dict) -> dict:  # in a Ray worker: its own logging, no progress lines
    return run_job(job)


def run_ray(jobs: list[dict], address: str | None, cpus: float, gpus: float, stage=None) -> list[dict]:
    """Every job not yet done as one Ray task asking for ``cpus`` / ``gpus``, on the cluster at ``address`` (None:
    start a local one); results in the jobs' order."""
    try:
        import ray
    except ImportError:
        raise ValueError("--executor ray needs Ray: pip install 'visionpad[ray]'") from None
    stage = stage or (lambda s: logger.info("%s", s))
    todo = [(i, j) for i, j in enumerate(jobs) if done(j) is None]
    out = [done(j) for j in jobs]
    if not todo:
        return out
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(_ray_job).options(num_cpus=cpus, num_gpus=gpus, max_retries=RAY_RETRIES,
                                              retry_exceptions=False)
        refs = {remote.remote(j): i for i, j in todo}
        stage(f"ray: {len(refs)} fine-tunes as tasks of {cpus:g} CPU / {gpus:g} GPU")
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                i = refs[ref]
                out[i] = ray.get(ref)
                stage(f"ray: {Path(jobs[i]['folder']).name} done ({len(refs) - len(pending)} of {len(refs)})")
    finally:
        if started:
            ray.shutdown()
    return out


def write_plan(jobs: list[dict], argv: list[str], path: Path) -> int:
    """PATH: one command line per job not yet done (``argv`` + ``--only TAG``), for a job array; returns how many."""
    import shlex

    from visionpad.io_utils import atomic_write_bytes

    lines = [shlex.join([*argv, "--only", Path(j["folder"]).name]) for j in jobs if done(j) is None]
    atomic_write_bytes(Path(path), ("".join(f"{line}\n" for line in lines)).encode())
    return len(lines)
