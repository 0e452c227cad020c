"""Elastic positions: the global order and the global batch do not depend on the number of ranks, so a position
saved on N ranks continues on M; over the run every sample of the epoch is consumed once (the padded tail of the
last global batch repeats the epoch's first samples), and a sample is augmented alike on any number of ranks."""

import collections
import itertools

import numpy as np
import pytest

from visionpad.datasets import AdjacentFrameDataset, AugmentConfig, StreamingLoader, partition
from visionpad.datasets.adjacent import ResumeMismatch

GB = 6  # divides 1, 2 and 3 ranks at batch size 1


@pytest.mark.parametrize("n,world,per_rank", list(itertools.product([1, 7, 12, 13], [1, 2, 3], [1, 2, 3])))
def test_the_global_batches_cover_the_padded_order_on_any_number_of_ranks(n, world, per_rank):
    order = partition.epoch_order(n, 0, 0, True)
    gb = world * per_rank
    ranks = [partition.rank_order(order, r, world, "pad", per_rank) for r in range(world)]
    L = partition.epoch_length(n, gb)
    assert all(len(r) == L // world == partition.per_rank_count(n, world, "pad", per_rank) for r in ranks)
    for j in range(L // gb):  # step j consumes positions [j*gb, (j+1)*gb) of the padded order, whatever the ranks
        got = np.concatenate([r[j * per_rank:(j + 1) * per_rank] for r in ranks])
        assert list(got) == list(np.resize(order, L)[j * gb:(j + 1) * gb])
    for r in range(world):
        for p in range(L // world):
            assert np.resize(order, L)[partition.global_position(p, r, world, per_rank)] == ranks[r][p]


def _ranks(shards, world, **kw):
    return [AdjacentFrameDataset(str(shards), world_size=world, rank=r, batch_size=1, global_batch=GB, seed=3,
                                 verify="none", offsets=(), **kw) for r in range(world)]


def _run(datasets, steps):
    """``steps`` optimizer steps of every rank (its accumulation batches each); the tokens consumed."""
    its = [iter(StreamingLoader(ds)) for ds in datasets]
    tokens = []
    for _ in range(steps):
        for ds, it in zip(datasets, its):
            for _ in range(ds.accumulation):
                tokens += next(it)["sample_token"]
    return tokens


@pytest.mark.parametrize("before,after", [(2, 1), (2, 3), (3, 2), (1, 3), (3, 1)])
def test_a_position_saved_on_n_ranks_continues_on_m_with_every_sample_once(shards, before, after):
    first = _ranks(shards, before)
    steps_per_epoch = len(first[0]) // first[0].per_rank
    assert steps_per_epoch >= 2 and first[0].accumulation == GB // before
    tokens = _run(first, 1)
    states = [ds.state_dict() for ds in first]
    assert len({s["global_consumed"] for s in states}) == 1 and states[0]["global_consumed"] == GB
    second = _ranks(shards, after)
    for ds in second:
        ds.load_state_dict(states[0])  # every rank reads rank 0's checkpoint
    tokens += _run(second, steps_per_epoch - 1)
    # one epoch: the padded order of the global batches, whatever the ranks were
    ref = AdjacentFrameDataset(str(shards), shuffle=True, seed=3, offsets=(), verify="none")
    n = ref.num_samples
    order = partition.epoch_order(n, 3, 0, True)
    want = [str(ref.src.meta.sample[ref.cur_rows[order[p % n]][0]]) for p in range(partition.epoch_length(n, GB))]
    assert collections.Counter(tokens) == collections.Counter(want)
    assert set(tokens) == {str(ref.src.meta.sample[r[0]]) for r in ref.cur_rows}  # nothing lost


def test_a_global_batch_that_the_ranks_do_not_divide_is_refused(shards):
    with pytest.raises(ValueError, match="global batch 6 is not a multiple of 4 rank"):
        AdjacentFrameDataset(str(shards), world_size=4, rank=0, global_batch=6, verify="none")
    a = AdjacentFrameDataset(str(shards), world_size=2, rank=0, global_batch=6, verify="none", offsets=())
    b = AdjacentFrameDataset(str(shards), world_size=2, rank=0, global_batch=4, verify="none", offsets=())
    with pytest.raises(ResumeMismatch, match="global_batch: saved 6 vs now 4"):
        b.load_state_dict(a.state_dict())


def test_a_sample_is_augmented_alike_on_any_number_of_ranks(shards):
    aug = AugmentConfig(bev_rot_deg=30)
    by_position = {}
    for world in (1, 2, 3):
        for ds in _ranks(shards, world, augment=aug):
            for p, s in enumerate(ds):
                gp = partition.global_position(p, ds.rank, world, ds.per_rank)
                by_position.setdefault(gp, {})[world] = (s["sample_token"], s["T_ego_cam"].numpy())
    assert len(by_position) == partition.epoch_length(ds.num_samples, GB)
    for gp, per_world in by_position.items():
        (tok1, T1), *others = per_world.values()
        assert len(others) == 2 and all(tok == tok1 and np.array_equal(T, T1) for tok, T in others), gp
