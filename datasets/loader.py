"""A DataLoader wrapper that counts what the trainer consumed, for exact mid-epoch resume."""

from __future__ import annotations

import torch
from torch.utils.data import DataLoader

from visionpad import threads

from .adjacent import AdjacentFrameDataset
from .collate import collate
from .mixture import MixtureDataset


class StreamingLoader:
    """Iterate one epoch from ``dataset.consumed``; ``state_dict()`` is valid between batches.

    The dataset's ``batch_size`` must equal the loader's (it decides the worker split)."""

    def __init__(self, dataset: AdjacentFrameDataset | MixtureDataset, num_workers: int = 0, prefetch_factor: int | None = None):
        self.dataset = dataset
        self.num_workers = num_workers
        self.kw = {} if num_workers == 0 else {"prefetch_factor": prefetch_factor or 2}

    def __len__(self):
        return -(-len(self.dataset) // self.dataset.batch_size)

    def __iter__(self):
        ds = self.dataset
        ds._driven = True  # this loader counts what the trainer consumed (workers included)
        try:
            if self.num_workers:
                threads.before_workers()
            kw = dict(self.kw)
            if self.num_workers and ds.reads_remotely:
                # pyarrow's S3 client (the AWS SDK) does not survive a fork: workers that read remote objects
                # start fresh (spawn) and open their own client from the pickled dataset
                kw["multiprocessing_context"] = "spawn"
            # its own generator: starting an iterator (here, at every epoch and on resume) draws the workers' base
            # seed from it, not from torch's global one, which the model's own draws (the volume arm's rays) use
            dl = DataLoader(ds, batch_size=ds.batch_size, num_workers=self.num_workers, collate_fn=collate,
                            worker_init_fn=threads.worker_init if self.num_workers else None,
                            generator=torch.Generator().manual_seed(ds.seed), **kw)
            for batch in dl:
                ds.consumed += len(batch["token"])
                yield batch
            ds.set_epoch(ds.epoch + 1)
        finally:
            ds._driven = False

    def state_dict(self) -> dict:
        return self.dataset.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.dataset.load_state_dict(state)
