"""prep on Ray (``--executor ray``) against a local Ray instance: the same bytes as local prep, a worker killed
mid-shard re-run by Ray, an s3:// output, one-line errors. One Ray instance for the module."""

import json
import os
import time
from pathlib import Path

import pytest

from visionpad.prep import PrepOptions, run_prep
from visionpad.prep.errors import PrepError
from visionpad.prep.shard_writer import write_shard
from visionpad.shards.verify import verify

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module", autouse=True)
def ray_instance():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def hashes(out: Path) -> dict:
    idx = json.loads((out / "index.json").read_text())
    return {sh["name"]: {k: f["sha256"] for k, f in sh["files"].items()} for sh in idx["shards"]}


def opts(root, out, **kw):
    return PrepOptions(dataroot=str(root), out=str(out), shard_size_mb=0.001, **kw)


def test_ray_prep_writes_the_bytes_of_local_prep(synth_root, shards, tmp_path):
    out = tmp_path / "ray"
    summary = run_prep(opts(synth_root, out, executor="ray"))
    assert summary["shards"] > 2 and hashes(out) == hashes(Path(shards))
    assert (out / "index.json").read_bytes() == (Path(shards) / "index.json").read_bytes()
    assert verify(out) == []


def test_a_worker_killed_mid_shard_is_rerun_and_the_index_is_complete(synth_root, shards, tmp_path):
    marker = tmp_path / "killed-once"

    def write_or_die(job):  # pickled by value into the Ray worker
        if job["name"] == "shard-00001" and not os.path.exists(marker):
            open(marker, "w").close()
            Path(job["out"], f"{job['name']}.cams.arrow.tmp-half").write_bytes(b"half a shard")
            os._exit(1)  # the worker process dies mid-shard, as on an OOM kill
        return write_shard(job)

    out = tmp_path / "ray"
    run_prep(opts(synth_root, out, executor="ray"), write=write_or_die)
    assert marker.exists()  # the kill happened, and Ray re-ran that task
    assert hashes(out) == hashes(Path(shards)) and verify(out) == []


def test_an_error_inside_a_task_is_one_line_and_no_index_is_written(synth_root, tmp_path):
    def broken(job):
        raise PrepError(f"{job['name']}: the disk is full")

    out = tmp_path / "ray"
    with pytest.raises(PrepError, match="the disk is full"):
        run_prep(opts(synth_root, out, executor="ray"), write=broken)
    assert not (out / "index.json").exists()


def test_an_unknown_executor_is_refused(synth_root, tmp_path):
    with pytest.raises(PrepError, match="--executor must be one of local, ray"):
        run_prep(opts(synth_root, tmp_path / "x", executor="dask"))


def test_ray_prep_to_s3(synth_root, shards, tmp_path):
    pytest.importorskip("moto")
    from tests.s3_server import make_bucket, s3_server
    from visionpad.shards import store as object_store

    uri = "s3://vp-ray/shards"
    saved = os.environ.get("AWS_ENDPOINT_URL")
    with s3_server() as (endpoint, _proxy):
        os.environ["AWS_ENDPOINT_URL"] = endpoint
        ray.shutdown()  # the tasks upload their shards themselves: Ray's workers start with the endpoint set
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
        try:
            make_bucket(endpoint, "vp-ray")
            staging = str(tmp_path / "staging")
            last = json.loads((Path(shards) / "index.json").read_text())["shards"][-1]["name"]
            written = tmp_path / "written"

            def fails_last(job):  # the others finish first; then the run stops with one line
                if job["name"] == last:
                    time.sleep(3)
                    raise PrepError(f"{job['name']}: the disk is full")
                return write_shard(job)

            with pytest.raises(PrepError, match="the disk is full"):
                run_prep(opts(synth_root, uri, executor="ray", staging=staging), write=fails_last)
            fs, root = object_store.s3_filesystem(uri)
            # a table a task uploaded, changed on the store since (same size): its shard is written again
            with fs.open_input_stream(f"{root}/shard-00000.cams.arrow") as f:
                damaged = bytearray(f.read())
            damaged[len(damaged) // 2] ^= 0xFF
            with fs.open_output_stream(f"{root}/shard-00000.cams.arrow") as f:
                f.write(bytes(damaged))

            def recording(job):
                with open(written, "a") as f:
                    f.write(job["name"] + "\n")
                return write_shard(job)

            s = run_prep(opts(synth_root, uri, executor="ray", staging=staging), write=recording)
            # the re-run resumed: only the failed shard and the damaged one were written again
            assert sorted(written.read_text().split()) == ["shard-00000", last]
            assert s["reused_shards"] == s["shards"] - 2
            with fs.open_input_stream(f"{root}/index.json") as f:
                remote = json.loads(f.read())
        finally:
            if saved is None:
                os.environ.pop("AWS_ENDPOINT_URL", None)
            else:
                os.environ["AWS_ENDPOINT_URL"] = saved
    local = json.loads((Path(shards) / "index.json").read_text())
    assert [sh["files"] for sh in remote["shards"]] == [sh["files"] for sh in local["shards"]]


def test_ray_prep_of_several_dataroots_writes_the_bytes_of_local_prep(tmp_path):
    from tests.prep.test_several_dataroots import SMALL
    from visionpad.synth import SynthOptions, generate

    generate(SynthOptions(out=str(tmp_path / "a"), version="v1.0-mini", **SMALL))
    generate(SynthOptions(out=str(tmp_path / "b"), version="v1.0-trainval", scene_offset=20, **SMALL))
    kw = dict(dataroots=(f"{tmp_path / 'b'}:v1.0-trainval",))
    run_prep(opts(tmp_path / "a", tmp_path / "local", **kw))
    run_prep(opts(tmp_path / "a", tmp_path / "ray", executor="ray", **kw))
    assert hashes(tmp_path / "ray") == hashes(tmp_path / "local")
    both = [json.loads((tmp_path / d / "index.json").read_text()) for d in ("local", "ray")]
    assert both[0]["sources"] == both[1]["sources"] and len(both[0]["sources"]) == 2
