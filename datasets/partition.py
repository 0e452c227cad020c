"""Epoch order, rank split and worker split as pure functions of (seed, epoch, rank, worker).

Contract (so that DDP never hangs, resume is exact, and a run may resume on another number of ranks):
* ``epoch_order``: a permutation of range(n) from (seed, epoch) only: the *global* order, the same on any number
  of ranks.
* The order is consumed in global batches of ``world * per_rank`` samples (``per_rank`` = a rank's share of one
  optimizer step: its batch size times its gradient-accumulation steps). ``pad`` (default) extends the order by
  repeating it from the start until it is a whole number of global batches; ``drop`` cuts the tail. Within global
  batch j, rank r takes the contiguous block ``[j*G + r*per_rank, j*G + (r+1)*per_rank)`` (``rank_order``). So
  after k optimizer steps the first k*G positions are consumed whatever the number of ranks was, and a run saved
  with N ranks continues on M ranks from global position k*G as long as the global batch G stays the same.
* ``worker_positions``: a rank's remaining order (after ``consumed`` samples) is cut into chunks of
  ``batch_size``; worker w takes chunks w, w + nw, ... A DataLoader that fetches batches from its workers
  round-robin therefore yields exactly the rank order, for any worker count.
"""

from __future__ import annotations

import numpy as np

MODES = ("pad", "drop")


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    if not shuffle:
        return np.arange(n, dtype=np.int64)
    return np.random.default_rng([seed, epoch]).permutation(n).astype(np.int64)


def epoch_length(n: int, global_batch: int, mode: str = "pad") -> int:
    """Positions of an epoch of ``n`` samples consumed in whole global batches (``pad``: up, ``drop``: down)."""
    if mode not in MODES:
        raise ValueError(f"rank split mode must be 'pad' or 'drop', got {mode!r}")
    return -(-n // global_batch) * global_batch if mode == "pad" else (n // global_batch) * global_batch


def rank_order(order: np.ndarray, rank: int, world_size: int, mode: str = "pad", per_rank: int = 1) -> np.ndarray:
    """The positions of ``order`` that ``rank`` consumes, in order (its block of every global batch)."""
    n = len(order)
    if n == 0:
        return order
    total = epoch_length(n, world_size * per_rank, mode)
    order = np.resize(order, total) if mode == "pad" else order[:total]  # resize repeats from the start
    return order.reshape(-1, world_size, per_rank)[:, rank].reshape(-1)


def per_rank_count(n: int, world_size: int, mode: str = "pad", per_rank: int = 1) -> int:
    return epoch_length(n, world_size * per_rank, mode) // world_size


def global_position(p: int, rank: int, world_size: int, per_rank: int = 1) -> int:
    """The epoch position of a rank's p-th sample (its identity for per-sample randomness, on any number of ranks)."""
    return (p // per_rank) * world_size * per_rank + rank * per_rank + p % per_rank


def worker_positions(n_rank: int, consumed: int, worker: int, num_workers: int, batch_size: int) -> np.ndarray:
    """Positions (into the rank's order) that ``worker`` yields, in order."""
    pos = np.arange(consumed, n_rank, dtype=np.int64)
    chunks = [pos[i:i + batch_size] for i in range(0, len(pos), batch_size)]
    mine = chunks[worker::num_workers]
    return np.concatenate(mine) if mine else np.zeros(0, np.int64)


MIX_SALT = 0x6D6978  # "mix": the batch order of a mixture draws from its own stream, apart from each stream's


def stream_order(n: int, count: int, seed: int, epoch: int, stream: int, shuffle: bool) -> np.ndarray:
    """``count`` sample indices of a stream of ``n`` for one epoch: whole passes over the stream, each a permutation
    of its own (seed, epoch, stream, pass), cut at ``count`` (so a repeat of 2.5 sees every sample twice and half of
    them a third time)."""
    if n == 0 or count == 0:
        return np.zeros(0, np.int64)
    passes = -(-count // n)
    parts = [np.arange(n, dtype=np.int64) if not shuffle else
             np.random.default_rng([seed, epoch, stream, q]).permutation(n).astype(np.int64) for q in range(passes)]
    return np.concatenate(parts)[:count]


def mixture_order(sizes, counts, seed: int, epoch: int, shuffle: bool, global_batch: int,
                  mode: str = "pad") -> tuple[np.ndarray, np.ndarray]:
    """(stream [L], index [L]) of one epoch over several streams, L a whole number of global batches: each
    stream's :func:`stream_order` cut into global batches of its own (``pad`` repeats its start to fill the last,
    ``drop`` cuts it), then the batches of all streams in an order drawn from (seed, epoch) (``shuffle``; else stream
    after stream), each stream's batches keeping their order. Every global batch holds one stream's samples, so a
    step never mixes two rigs; the order depends on nothing but its arguments, so a run resumes on any number of
    ranks from a global position (see the module's contract)."""
    batches = []
    for k, (n, c) in enumerate(zip(sizes, counts)):
        idx = stream_order(n, c, seed, epoch, k, shuffle)
        total = epoch_length(len(idx), global_batch, mode)
        idx = np.resize(idx, total) if mode == "pad" else idx[:total]
        batches.append(idx.reshape(-1, global_batch))
    slots = np.concatenate([np.full(len(b), k, np.int64) for k, b in enumerate(batches)])
    if not slots.size:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if shuffle:
        slots = slots[np.random.default_rng([seed, epoch, MIX_SALT]).permutation(len(slots))]
    taken = [0] * len(batches)
    stream, index = [], []
    for k in slots:
        stream.append(np.full(global_batch, k, np.int64))
        index.append(batches[k][taken[k]])
        taken[k] += 1
    return np.concatenate(stream), np.concatenate(index)
