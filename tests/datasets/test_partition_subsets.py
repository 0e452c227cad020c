"""Pure functions: subsets, epoch order, rank and worker splits."""

import itertools

import numpy as np
import pytest

from visionpad.datasets import partition
from visionpad.datasets.subsets import select_scenes

TOKENS = [f"{i:032x}" for i in range(0, 850 * 7919, 7919)]


def test_subsets_nested_deterministic_and_order_free():
    subs = [select_scenes(TOKENS, f, seed=0) for f in (0.1, 0.25, 0.5, 1.0)]
    for a, b in zip(subs, subs[1:]):
        assert set(a) < set(b)
    assert [len(s) for s in subs] == [85, 213, 425, 850]
    assert select_scenes(list(reversed(TOKENS)), 0.25, 0) == subs[1]
    assert set(select_scenes(TOKENS, 0.25, seed=1)) != set(subs[1])
    with pytest.raises(ValueError):
        select_scenes(TOKENS, 0.0)


def test_epoch_order_is_a_pure_permutation():
    a = partition.epoch_order(100, 3, 5, True)
    assert sorted(a) == list(range(100))
    assert (a == partition.epoch_order(100, 3, 5, True)).all()
    assert not (a == partition.epoch_order(100, 3, 6, True)).all()


@pytest.mark.parametrize("n,world,workers,bs", list(itertools.product([1, 7, 10, 33], [1, 2, 3, 4], [1, 2, 3], [1, 2, 5])))
def test_equal_rank_counts_and_worker_cover(n, world, workers, bs):
    order = partition.epoch_order(n, 0, 0, True)
    for mode in ("pad", "drop"):
        per = [partition.rank_order(order, r, world, mode) for r in range(world)]
        assert len({len(p) for p in per}) == 1 == len({partition.per_rank_count(n, world, mode)} | {len(per[0])})
        if mode == "pad":
            assert set(np.concatenate(per)) == set(range(n))  # nothing lost
        else:
            assert len(set(np.concatenate(per))) == len(np.concatenate(per))  # nothing repeated
        for p in per:
            for consumed in (0, min(len(p), bs + 1)):
                got = [partition.worker_positions(len(p), consumed, w, workers, bs) for w in range(workers)]
                # round-robin batches over workers reproduces the rank order exactly
                batches = [list(np.array_split(g, range(bs, len(g), bs))) if len(g) else [] for g in got]
                merged = []
                for i in range(max(len(b) for b in batches)):
                    for b in batches:
                        if i < len(b):
                            merged.extend(b[i].tolist())
                assert merged == list(range(consumed, len(p)))
