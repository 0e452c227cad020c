"""prep on a multi-node Ray cluster without a shared folder: ``ray.cluster_utils.Cluster`` on one machine (a head
that runs no task and two worker nodes), an ``s3://`` output on the S3 test server. Each task writes its shard in a
folder of its own node and uploads it; the driver's staging folder never holds a table. A node removed while its
task runs (its raylet killed) has the task re-run on the other node; the index is complete and its shards are the
bytes of a local prep."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import pytest

from visionpad.prep import PrepOptions, run_prep
from visionpad.prep.shard_writer import write_shard

ray = pytest.importorskip("ray")
pytest.importorskip("moto")

TASK_S = 1.5  # each shard task takes this long at least, so that a node can be removed while one runs


def slow_writer(starts: Path):
    """write_shard, held TASK_S first; every start appended to ``starts`` (the evidence of a re-run)."""

    def write(job):  # pickled by value into the Ray workers
        import time as _t

        import ray as _ray

        with open(starts, "a") as f:
            f.write(f"{job['name']} {_ray.get_runtime_context().get_node_id()}\n")
        _t.sleep(TASK_S)
        return write_shard(job)

    return write


@pytest.mark.slow
def test_prep_on_a_ray_cluster_without_a_shared_folder(synth_root, shards, tmp_path):
    from ray.cluster_utils import Cluster

    from tests.s3_server import make_bucket, s3_server
    from visionpad.shards import store as object_store

    uri, staging = "s3://vp-cluster/shards", tmp_path / "staging"
    saved = os.environ.get("AWS_ENDPOINT_URL")
    with s3_server() as (endpoint, _proxy):
        os.environ["AWS_ENDPOINT_URL"] = endpoint  # the nodes' raylets start with it (each node's own credentials)
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
        try:
            nodes = [cluster.add_node(num_cpus=1) for _ in range(2)]
            cluster.wait_for_nodes()
            ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False, configure_logging=False)
            make_bucket(endpoint, "vp-cluster")
            result, seen_tables = {}, []

            def prep():
                try:
                    result["summary"] = run_prep(PrepOptions(dataroot=str(synth_root), out=uri, shard_size_mb=0.001,
                                                             executor="ray", staging=str(staging)),
                                                write=slow_writer(tmp_path / "starts"))
                except BaseException as e:  # noqa: BLE001 - reported by the test below
                    result["error"] = e

            t = threading.Thread(target=prep)
            t.start()
            # not the node the driver is connected to (on one machine it joins any raylet; cluster_utils refuses
            # to remove that one): the driver's raylet socket, as cluster_utils.remove_node compares it
            mine = ray._private.worker._global_node._raylet_socket_name
            victim = next(n for n in nodes if n._raylet_socket_name != mine)

            def running_on_victim():  # a task started there whose shard is not done yet
                lines = (tmp_path / "starts").read_text().split("\n") if (tmp_path / "starts").exists() else []
                return any(ln.endswith(victim.node_id) and not (staging / f"{ln.split()[0]}.done.json").exists()
                           for ln in lines if ln)

            deadline = time.time() + 120
            while time.time() < deadline and not running_on_victim():
                time.sleep(0.02)
            assert running_on_victim(), "no task ran on the second worker node"
            cluster.remove_node(victim)  # its raylet is killed, with the task it was running
            while t.is_alive():
                seen_tables += [p.name for p in staging.glob("*.arrow")]
                t.join(timeout=0.05)
            assert "error" not in result, result.get("error")
            fs, root = object_store.s3_filesystem(uri)
            with fs.open_input_stream(f"{root}/index.json") as f:
                remote = json.loads(f.read())
            names = set(object_store.list_names(fs, root))
        finally:
            ray.shutdown()
            cluster.shutdown()
            if saved is None:
                os.environ.pop("AWS_ENDPOINT_URL", None)
            else:
                os.environ["AWS_ENDPOINT_URL"] = saved
    assert seen_tables == [] and not staging.exists()  # the driver never held a shard table
    local = json.loads((Path(shards) / "index.json").read_text())
    assert [sh["files"] for sh in remote["shards"]] == [sh["files"] for sh in local["shards"]]
    assert result["summary"]["shards"] == len(local["shards"]) > 2
    assert {f["file"] for sh in remote["shards"] for f in sh["files"].values()} <= names
    starts = [ln.split()[0] for ln in (tmp_path / "starts").read_text().splitlines()]
    assert len(starts) > len(set(starts)) == len(local["shards"])  # the removed node's task ran again elsewhere
