"""Training streams: several shard folders (here two rigs: the nuScenes six and an eight-camera ring) read as one
epoch, each in its share, one rig per global batch, resumed exactly and on another number of ranks; one plain
folder stays the single-folder dataset."""

from __future__ import annotations

import collections
import json

import numpy as np
import pytest

from visionpad.config import make_config
from visionpad.datasets import AdjacentFrameDataset, StreamingLoader
from visionpad.datasets import partition
from visionpad.datasets.mixture import MixtureDataset
from visionpad.datasets.position import ResumeMismatch
from visionpad.datasets.streams import StreamError, StreamSpec, as_streams, epoch_counts, parse_stream, read_mixture
from visionpad.train import build

def _cfg(*extra):
    return make_config("cpu-tiny", ["train_split=all", "batch_size=2", *extra])


def _mixture(shards, ring_shards, *extra, rank=0, world=1, global_batch=None, streams=None):
    return build.dataset(_cfg(*extra), str(shards), "train", rank=rank, world=world, global_batch=global_batch,
                         streams=streams or [str(shards), f"{ring_shards}:0.5"])


def test_stream_arguments_parse_and_bad_ones_are_one_line_errors(tmp_path):
    assert parse_stream("runs/a") == StreamSpec("runs/a")
    assert parse_stream("runs/a:0.25") == StreamSpec("runs/a", repeat=0.25)
    assert parse_stream("s3://bucket/prefix") == StreamSpec("s3://bucket/prefix")   # a URI's colon is its own
    assert parse_stream("s3://bucket/prefix:2") == StreamSpec("s3://bucket/prefix", repeat=2.0)
    assert parse_stream("runs/x:abc") == StreamSpec("runs/x:abc")                 # not a number: part of the name
    for bad in ("runs/a:0", "runs/a:-1", "runs/a:nan"):
        with pytest.raises(StreamError, match="expected a number > 0"):
            parse_stream(bad)
    mix = tmp_path / "mix.json"
    mix.write_text(json.dumps({"streams": [{"shards": "a", "proportion": 3}, {"shards": "/abs/b", "proportion": 1,
                                                                              "subset": 0.5, "split": "all",
                                                                              "cameras": ["CAMERA_0"]}]}))
    a, b = as_streams(str(mix))
    assert a == StreamSpec(str(tmp_path / "a"), proportion=3.0)                  # relative to the file's folder
    assert b == StreamSpec("/abs/b", proportion=1.0, subset=0.5, split="all", cameras=("CAMERA_0",))
    for doc, msg in [({"streams": [{"shards": "a", "weight": 1}]}, r"streams\[0\]: unknown key 'weight'"),
                     ({"streams": []}, "1 to 64 streams"), ({"streams": [{"shards": "a", "subset": 2}]}, "subset"),
                     ({"streams": [{"path": "a"}]}, r"streams\[0\]: expected an object with \"shards\"")]:
        mix.write_text(json.dumps(doc))
        with pytest.raises(StreamError, match=msg):
            read_mixture(mix)
    mix.write_text("{not json")
    with pytest.raises(StreamError, match="not a JSON mixture file"):
        read_mixture(mix)
    with pytest.raises(StreamError, match="every stream a proportion, or none"):
        as_streams([StreamSpec("a", proportion=1.0), StreamSpec("b")])


def test_epoch_counts_follow_the_repeat_or_the_proportion():
    assert epoch_counts([10, 40], [StreamSpec("a"), StreamSpec("b", repeat=0.25)]) == [10, 10]
    assert epoch_counts([10, 40], [StreamSpec("a", repeat=2.5), StreamSpec("b", repeat=0.01)]) == [25, 1]
    # proportions of an epoch as long as both streams together
    assert epoch_counts([10, 40], [StreamSpec("a", proportion=1), StreamSpec("b", proportion=4)]) == [10, 40]
    assert epoch_counts([10, 40], [StreamSpec("a", proportion=1), StreamSpec("b", proportion=1)]) == [25, 25]


def test_the_mixture_order_holds_one_stream_per_global_batch_and_each_stream_in_its_share():
    sizes, counts, G = [7, 5], [17, 3], 4
    for shuffle in (True, False):
        stream, index = partition.mixture_order(sizes, counts, 3, 1, shuffle, G)
        assert len(stream) % G == 0
        blocks = stream.reshape(-1, G)
        assert (blocks == blocks[:, :1]).all()                        # one stream per global batch
        for k, (n, c) in enumerate(zip(sizes, counts)):
            mine = index[stream == k]
            assert len(mine) == -(-c // G) * G                        # its share, its last batch filled from its start
            seen = collections.Counter(mine[:c].tolist())
            assert set(seen) <= set(range(n))
            assert sorted(seen.values())[0] >= c // n and max(seen.values()) <= -(-c // n)  # whole passes first
            assert np.array_equal(mine[c:], mine[:len(mine) - c])     # the fill repeats its start
        again = partition.mixture_order(sizes, counts, 3, 1, shuffle, G)
        assert np.array_equal(again[0], stream) and np.array_equal(again[1], index)
    other = partition.mixture_order(sizes, counts, 3, 2, True, G)
    assert not np.array_equal(other[1], partition.mixture_order(sizes, counts, 3, 1, True, G)[1])  # a new epoch


def _tokens(batches):
    return [t for b in batches for t in b["sample_token"]]


def test_two_rigs_train_as_one_epoch_with_a_rig_per_batch(shards, ring_shards):
    ds = _mixture(shards, ring_shards)
    assert isinstance(ds, MixtureDataset)
    six, ring = ds.streams
    assert ds.counts == [six.num_samples, int(round(0.5 * ring.num_samples))]
    batches = list(StreamingLoader(ds))
    by_stream = {str(six.src.meta.sample[r[0]]): 0 for r in six.cur_rows}
    by_stream |= {str(ring.src.meta.sample[r[0]]): 1 for r in ring.cur_rows}
    got = collections.Counter()
    for b in batches:
        k = {by_stream[t] for t in b["sample_token"]}
        assert len(k) == 1                                             # one rig per batch
        k = k.pop()
        V = len(ds.streams[k].channels)
        assert b["images"].shape[1] == V and b["K"].shape[1] == V
        assert [c[0] for c in b["channel"]] == [ds.streams[k].channels[0]] * len(b["channel"])  # its reference camera
        got[k] += len(b["sample_token"])
    assert got == {k: -(-c // ds.global_batch) * ds.global_batch for k, c in enumerate(ds.counts)}
    assert len(batches) == len(StreamingLoader(ds)) and ds.epoch == 1
    # each stream's first `count` samples of the epoch: every sample of the six-camera stream once, half the ring's
    order = collections.Counter(_tokens(batches))
    assert all(order[t] >= 1 for t, k in by_stream.items() if k == 0)
    assert sum(1 for t, k in by_stream.items() if k == 1 and order[t]) >= ds.counts[1]


def test_a_mixture_resumes_exactly_and_on_another_number_of_ranks(shards, ring_shards):
    G, sweeps = 4, ("batch_size=1", "anchor=sweeps")  # every sweep a sample: enough global batches to cut
    whole = _mixture(shards, ring_shards, *sweeps, global_batch=G)
    ref = _tokens(StreamingLoader(whole))
    assert len(ref) >= 3 * G
    # one process: stop after two global batches, resume in a new dataset
    cut = _mixture(shards, ring_shards, *sweeps, global_batch=G)
    it, head = iter(StreamingLoader(cut)), []
    for _ in range(2 * G):
        head += next(it)["sample_token"]
    state = cut.state_dict()
    assert state["global_consumed"] == 2 * G
    again = _mixture(shards, ring_shards, *sweeps, global_batch=G)
    again.load_state_dict(json.loads(json.dumps(state)))              # a checkpoint round trip
    assert head + _tokens(StreamingLoader(again)) == ref
    # the same position on two ranks: rank r's block of every later global batch
    parts = []
    for rank in (0, 1):
        ds = _mixture(shards, ring_shards, *sweeps, rank=rank, world=2, global_batch=G)
        ds.load_state_dict(state)
        parts.append(_tokens(StreamingLoader(ds)))
    rest = ref[2 * G:]
    merged = [t for j in range(len(rest) // G) for r in (0, 1) for t in parts[r][j * G // 2:(j + 1) * G // 2]]
    assert merged == rest
    other = _mixture(shards, ring_shards, *sweeps, global_batch=G, streams=[str(shards), f"{ring_shards}:1"])
    with pytest.raises(ResumeMismatch, match="another configuration"):
        other.load_state_dict(state)


def test_one_plain_stream_is_the_single_folder_dataset(shards, ring_shards):
    cfg = _cfg()
    one = build.dataset(cfg, str(shards), "train", streams=[str(shards)])
    assert type(one) is AdjacentFrameDataset
    direct = build.dataset(cfg, str(shards), "train")
    assert _tokens(StreamingLoader(one)) == _tokens(StreamingLoader(direct))
    assert one.identity() == direct.identity()
    # a folder with a share of its own is a mixture of one
    assert isinstance(build.dataset(cfg, str(shards), "train", streams=[f"{shards}:2"]), MixtureDataset)


def test_a_stream_that_cannot_be_read_names_itself(shards, ring_shards, tmp_path):
    with pytest.raises(StreamError, match=r"stream 2 \(.*\): cameras: CAM_FRONT not in"):
        _mixture(shards, ring_shards, streams=[StreamSpec(str(shards)),
                                               StreamSpec(str(ring_shards), cameras=("CAM_FRONT",))])
    # a stream's own cameras: the ring's first two, the reference camera first
    ds = _mixture(shards, ring_shards, streams=[StreamSpec(str(shards)),
                                                StreamSpec(str(ring_shards), cameras=("CAMERA_1", "CAMERA_0"))])
    assert ds.streams[1].channels == ["CAMERA_0", "CAMERA_1"]
    ds.save_scene_list(tmp_path / "scenes.json")
    saved = json.loads((tmp_path / "scenes.json").read_text())
    assert [s["shards"] for s in saved["streams"]] == [str(shards), str(ring_shards)]
    assert saved["streams"][1]["cameras"] == ["CAMERA_1", "CAMERA_0"]
    assert set(saved["scene_names"]) == set(ds.streams[0].scene_names) | set(ds.streams[1].scene_names)
