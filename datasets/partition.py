"""Epoch order, rank split and worker split as pure functions of (seed, epoch, rank, worker).

Contract (so that DDP never hangs and resume is exact):
* ``epoch_order``: a permutation of range(n) from (seed, epoch) only.
* ``rank_order``: every rank gets the same number of samples. ``pad`` (default) extends the
  order by repeating it from the start until it divides by world_size; ``drop`` cuts the tail.
  Rank r takes positions r, r + W, r + 2W, ...
* ``worker_positions``: a rank's remaining order (after ``consumed`` samples) is cut into chunks
  of ``batch_size``; worker w takes chunks w, w + nw, ... A DataLoader that fetches batches
  from its workers round-robin therefore yields exactly the rank order, for any worker count.
"""

from __future__ import annotations

import numpy as np


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    if not shuffle:
        return np.arange(n, dtype=np.int64)
    return np.random.default_rng([seed, epoch]).permutation(n).astype(np.int64)


def rank_order(order: np.ndarray, rank: int, world_size: int, mode: str = "pad") -> np.ndarray:
    n = len(order)
    if n == 0:
        return order
    if mode == "pad":
        total = -(-n // world_size) * world_size
        order = np.resize(order, total)  # repeats from the start
    elif mode == "drop":
        total = (n // world_size) * world_size
        order = order[:total]
    else:
        raise ValueError(f"rank split mode must be 'pad' or 'drop', got {mode!r}")
    return order[rank::world_size]


def per_rank_count(n: int, world_size: int, mode: str = "pad") -> int:
    return -(-n // world_size) if mode == "pad" else n // world_size


def worker_positions(n_rank: int, consumed: int, worker: int, num_workers: int, batch_size: int) -> np.ndarray:
    """Positions (into the rank's order) that ``worker`` yields, in order."""
    pos = np.arange(consumed, n_rank, dtype=np.int64)
    chunks = [pos[i:i + batch_size] for i in range(0, len(pos), batch_size)]
    mine = chunks[worker::num_workers]
    return np.concatenate(mine) if mine else np.zeros(0, np.int64)
