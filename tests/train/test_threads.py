"""The CPU thread budget: ranks x (torch threads + loader workers) within the machine's cores."""

import logging

import cv2
import pytest
import torch

from visionpad import threads


@pytest.fixture
def machine(monkeypatch):
    def set_(cores, ranks=None, omp=None):
        monkeypatch.setattr(threads, "available_cores", lambda: cores)
        for k, v in (("LOCAL_WORLD_SIZE", ranks), ("OMP_NUM_THREADS", omp)):
            if v is None:
                monkeypatch.delenv(k, raising=False)
            else:
                monkeypatch.setenv(k, str(v))
    return set_


@pytest.mark.parametrize("cores,ranks,workers,expected", [
    (2, None, 0, 2), (2, 2, 0, 1), (2, None, 1, 1), (2, None, 4, 1), (16, 4, 2, 2), (16, None, 3, 13), (3, 2, 0, 1)])
def test_default_threads_share_the_cores(machine, cores, ranks, workers, expected):
    machine(cores, ranks)
    n, _ = threads.plan(workers)
    assert n == expected
    # never more threads on the machine than cores while every process keeps at least one
    r = ranks or 1
    assert r * (n + workers) <= max(cores, r * (1 + workers))


def test_explicit_threads_are_obeyed_and_oversubscription_is_warned(machine, caplog):
    machine(2, omp=4)
    with caplog.at_level(logging.WARNING, "visionpad.threads"):
        assert threads.plan(0) == (4, "OMP_NUM_THREADS")
    assert "oversubscribes the 2 core(s)" in caplog.text
    machine(8)
    caplog.clear()
    with caplog.at_level(logging.WARNING, "visionpad.threads"):
        assert threads.plan(1, requested=3)[0] == 3
    assert not caplog.text
    old = torch.get_num_threads()
    try:
        assert threads.configure(0, 1) == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(old)


def test_loader_workers_run_one_thread(shards):
    from visionpad.datasets import AdjacentFrameDataset, StreamingLoader

    class Probe(AdjacentFrameDataset):
        def build_sample(self, i, rng):
            s = super().build_sample(i, rng)
            s["threads"] = (torch.get_num_threads(), cv2.getNumThreads())
            return s

    import numpy as np

    cv2.setNumThreads(2)
    cv2.resize(np.zeros((1200, 1600, 3), np.uint8), (800, 600))  # this process's OpenCV pool is running at the fork
    ds = Probe(str(shards), shuffle=False)
    got = {tuple(t) for b in StreamingLoader(ds, num_workers=2) for t in b["threads"]}  # one (torch, cv2) per sample
    assert got and all(x == (1, 1) for x in got), got
