"""``MixtureDataset``: several training streams (``streams``), each an :class:`AdjacentFrameDataset` of its own shard
folder, rig, subset and split, read as one epoch.

The epoch is :func:`partition.mixture_order`: each stream's share of samples (its repeat or proportion), cut into
global batches of its own and the batches of all streams interleaved in an order drawn from (seed, epoch). A global
batch (an optimizer step) therefore holds one stream's samples: one rig, one camera count and image size per batch,
each with its own reference camera (the stream's first camera). The rank and worker split, the per-sample
randomness and the saved position are those of the single-folder dataset (``partition``, ``position``): a run
resumes exactly, and on another number of ranks with the same global batch.

An undecodable image (``on_bad_image='skip'``) is replaced in place by the next decodable sample of its own stream,
so no batch mixes two rigs.
"""

from __future__ import annotations

import logging

import numpy as np
from torch.utils.data import IterableDataset, get_worker_info

from visionpad.io_utils import atomic_write_json

from . import partition
from .adjacent import AdjacentFrameDataset
from .frames import ImageDecodeError
from .position import EpochPosition
from .streams import StreamSpec, epoch_counts

logger = logging.getLogger(__name__)


class MixtureDataset(EpochPosition, IterableDataset):
    def __init__(self, streams: list[AdjacentFrameDataset], specs: list[StreamSpec]):
        """``streams``: one training dataset per stream, built with the same seed, shuffle, batch, ranks and global
        batch (the run's); their epoch position is replaced by the mixture's. ``specs``: their shares."""
        super().__init__()
        if len(streams) != len(specs) or not streams:
            raise ValueError("MixtureDataset: one spec per stream dataset, at least one")
        self.streams, self.specs = list(streams), list(specs)
        first = self.streams[0]
        shared = ("seed", "shuffle", "batch_size", "rank_mode", "world_size", "rank", "global_batch", "on_bad_image")
        for ds in self.streams[1:]:
            differ = [k for k in shared if getattr(ds, k) != getattr(first, k)]
            if differ:
                raise ValueError(f"MixtureDataset: the streams' datasets differ in {', '.join(differ)}")
        for k in shared:
            setattr(self, k, getattr(first, k))
        self.per_rank = first.per_rank
        self.sizes = [s.num_samples for s in self.streams]
        self.counts = epoch_counts(self.sizes, self.specs)
        self._init_position()
        self._length = sum(partition.epoch_length(c, self.global_batch, self.rank_mode) for c in self.counts)
        for a in range(len(self.streams)):
            for b in range(a + 1, len(self.streams)):
                shared = sorted(set(self.streams[a].scene_tokens) & set(self.streams[b].scene_tokens))
                if shared:
                    logger.warning("streams %d (%s) and %d (%s) share %d scene(s) (first %s): those are read by both, "
                                   "as often as the two shares add up to", a + 1, self.specs[a].source, b + 1,
                                   self.specs[b].source, len(shared), shared[0])
        for spec, ds, c in zip(self.specs, self.streams, self.counts):
            logger.info("stream %s: %d samples, %d per epoch (%d cameras: %s)", spec.source, ds.num_samples, c,
                        len(ds.channels), ", ".join(ds.channels))

    # what the recipe and the tasks read of a training dataset
    @property
    def src(self):
        """The first stream's source (where validation and previews read)."""
        return self.streams[0].src

    @property
    def reads_remotely(self) -> bool:
        return any(s.src.reads_remotely for s in self.streams)

    @property
    def channels(self) -> list[str]:
        return self.streams[0].channels

    @property
    def scene_names(self) -> list[str]:
        return sorted({n for s in self.streams for n in s.scene_names})

    @property
    def occ_class_counts(self):
        counts = [s.occ_class_counts for s in self.streams if s.occ_class_counts is not None]
        return None if not counts else np.sum(counts, axis=0)

    @property
    def num_samples(self) -> int:
        """Samples of an epoch (the streams' shares, before the global batches are filled)."""
        return int(sum(self.counts))

    def __len__(self):
        return self._length // self.world_size

    def identity(self) -> dict:
        return {"streams": [{**ds.identity(), "share": spec.describe()} for ds, spec in zip(self.streams, self.specs)],
                "seed": self.seed, "shuffle": self.shuffle, "global_batch": self.global_batch,
                "batch_size": self.batch_size, "rank_mode": self.rank_mode}

    def save_scene_list(self, path) -> None:
        atomic_write_json(path, {"scene_names": self.scene_names,
                                 "streams": [{**spec.describe(), "subset": ds.subset, "subset_seed": ds.subset_seed,
                                              "scene_tokens": list(ds.scene_tokens), "scene_names": list(ds.scene_names),
                                              "samples_per_epoch": c}
                                             for spec, ds, c in zip(self.specs, self.streams, self.counts)]})

    def epoch_order(self) -> tuple[np.ndarray, np.ndarray]:
        return partition.mixture_order(self.sizes, self.counts, self.seed, self.epoch, self.shuffle, self.global_batch,
                                       self.rank_mode)

    def rank_order(self) -> tuple[np.ndarray, np.ndarray]:
        """(stream, index) of the samples this rank consumes this epoch, in order."""
        stream, index = self.epoch_order()
        mine = partition.rank_order(np.arange(len(stream)), self.rank, self.world_size, "pad", self.per_rank)
        return stream[mine], index[mine]

    def _sample(self, k: int, i: int, rng) -> dict:
        """Stream k's sample i, or with ``on_bad_image='skip'`` the next of its samples that decodes."""
        ds = self.streams[k]
        for j in range(ds.num_samples):
            try:
                return ds.build_sample((i + j) % ds.num_samples, rng)
            except ImageDecodeError as e:
                if self.on_bad_image == "raise":
                    raise
                self.bad_images += 1
                logger.warning("skipping sample %d of stream %s: %s", (i + j) % ds.num_samples, self.specs[k].source, e)
        raise ImageDecodeError(f"stream {self.specs[k].source}: no sample decodes")

    def __iter__(self):
        info = get_worker_info()
        count_here = self._note_worker(info)
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        stream, index = self.rank_order()
        for p in partition.worker_positions(len(stream), self.consumed, wid, nw, self.batch_size):
            gp = partition.global_position(int(p), self.rank, self.world_size, self.per_rank)
            s = self._sample(int(stream[p]), int(index[p]), np.random.default_rng([self.seed, self.epoch, gp]))
            if count_here:
                self.consumed += 1
            yield s
        self._after_epoch(count_here)
