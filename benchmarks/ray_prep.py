"""Prep's throughput on a multi-node Ray cluster against one node: the same world, the same shards, one run.

Three ways to prep one world, round-robin, each ``--rounds`` times after one warm-up round (Ray starts its workers):

* ``pool``: ``--executor local --workers 2`` into a local folder (the single-machine baseline);
* ``ray-1-node``: a ``ray.cluster_utils.Cluster`` with a head that runs no task and one node of 2 CPUs, writing to
  the S3 test server (``--out s3://...``: each task uploads its own shard);
* ``ray-2-nodes``: the same with two nodes of 1 CPU each (no folder shared between them).

All nodes are processes of this machine, so the two-node cluster shares the same cores as the one-node one: the
ratio measures what spreading a prep over nodes costs (scheduling, per-node upload), not what more machines buy.

    python -m benchmarks.ray_prep --work runs/ray_prep [--dataroot W] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

from benchmarks.common import machine


def _world(work: Path, dataroot: str | None) -> Path:
    if dataroot:
        return Path(dataroot)
    from visionpad.synth import SynthOptions, generate, world_matches

    opt = SynthOptions(out=str(work / "world"), version="v1.0-mini", scenes=6, seconds=4.0, width=320, height=180,
                       occ3d=False, workers=2)
    if not world_matches(work / "world", opt):
        generate(opt)
    return work / "world"


def _prep(root: Path, out: str, **kw) -> tuple[float, int]:
    import shutil

    from visionpad.prep import PrepOptions, run_prep

    if not out.startswith("s3://"):
        shutil.rmtree(out, ignore_errors=True)
    t = time.perf_counter()
    s = run_prep(PrepOptions(dataroot=str(root), out=out, shard_size_mb=4.0, **kw))
    return time.perf_counter() - t, s["images"]


def _on_cluster(root: Path, work: Path, nodes: list[int], rounds: int, endpoint: str, bucket: str) -> list[float]:
    import ray
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    try:
        for cpus in nodes:
            cluster.add_node(num_cpus=cpus)
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False, configure_logging=False)
        times = []
        for r in range(rounds + 1):  # round 0 starts Ray's workers: not counted
            s, _ = _prep(root, f"s3://{bucket}/r{r}", executor="ray", staging=str(work / "staging"))
            if r:
                times.append(s)
        return times
    finally:
        ray.shutdown()
        cluster.shutdown()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="runs/ray_prep")
    ap.add_argument("--dataroot", default=None, help="a v1.0-mini dataroot (default: a 6-scene world written here)")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    work = Path(a.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    root = _world(work, a.dataroot)
    from tests.s3_server import make_bucket, s3_server

    res: dict = {"machine": machine(), "rounds": a.rounds}
    pool = []
    for r in range(a.rounds + 1):
        s, res["images"] = _prep(root, str(work / "pool"), workers=2)
        if r:
            pool.append(s)
    res["pool"] = pool
    saved = os.environ.get("AWS_ENDPOINT_URL")
    with s3_server() as (endpoint, _proxy):
        os.environ["AWS_ENDPOINT_URL"] = endpoint  # the nodes' raylets start with it
        try:
            for name, nodes in (("ray-1-node", [2]), ("ray-2-nodes", [1, 1])):
                bucket = f"vp-{name}"
                make_bucket(endpoint, bucket)
                res[name] = _on_cluster(root, work, nodes, a.rounds, endpoint, bucket)
        finally:
            os.environ.pop("AWS_ENDPOINT_URL", None) if saved is None else os.environ.update(AWS_ENDPOINT_URL=saved)
    (work / "results.json").write_text(json.dumps(res, indent=1))
    med = {k: statistics.median(res[k]) for k in ("pool", "ray-1-node", "ray-2-nodes")}
    print(f"{res['machine']}; {res['images']} images, median of {a.rounds}")
    print("| prep | s | images/s | throughput vs ray-1-node |\n|---|---|---|---|")
    for k, v in med.items():
        print(f"| {k} | {v:.2f} | {res['images'] / v:.0f} | {med['ray-1-node'] / v:.2f}x |")


if __name__ == "__main__":
    main()
