"""Where a training dataset is in its epoch, saved and restored exactly on any number of ranks: the part that the
single-folder dataset (``adjacent``) and a mixture of streams (``mixture``) share. See ``partition`` for the
contract that makes a global position meaningful across rank counts."""

from __future__ import annotations

import multiprocessing


class ResumeMismatch(ValueError):
    """A saved loader state that does not belong to this dataset configuration."""


class EpochPosition:
    """Epoch and consumed count of a dataset that is iterated in global batches.

    The class using it sets ``world_size``, ``rank``, ``global_batch``, ``per_rank``, ``batch_size`` and defines
    ``identity()`` (what a saved position is valid for) and ``__len__`` (samples per rank per epoch)."""

    def _init_position(self) -> None:
        self.epoch, self.consumed, self.bad_images = 0, 0, 0
        self._driven = False                              # StreamingLoader counts consumption itself
        self._worker_flag = multiprocessing.RawValue("b", 0)  # set by a worker of a plain DataLoader

    @property
    def accumulation(self) -> int:
        """Batches of ``batch_size`` per optimizer step on this rank (the global batch kept on any number of ranks)."""
        return self.per_rank // self.batch_size

    def identity(self) -> dict:
        raise NotImplementedError

    def _state_extra(self) -> dict:
        return {}

    def global_consumed(self) -> int:
        """Epoch positions consumed by all ranks together: whole global batches (one process: every sample)."""
        if self.world_size == 1:
            return self.consumed
        if self.consumed % self.per_rank:
            raise RuntimeError(f"state_dict(): this rank is {self.consumed % self.per_rank} sample(s) into a global "
                               f"batch of {self.global_batch}; save between optimizer steps")
        return self.consumed // self.per_rank * self.global_batch

    def state_dict(self) -> dict:
        """The position to resume from, on this or another number of ranks: exact after iterating this dataset
        directly or through ``StreamingLoader``; refused after a plain DataLoader's worker processes iterated it
        (their progress is invisible here)."""
        if self._worker_flag.value and not self._driven:
            raise RuntimeError("state_dict(): DataLoader worker processes iterated this dataset, so this process "
                               "cannot know how far; use visionpad.datasets.StreamingLoader (exact resume with "
                               "workers) or iterate the dataset in this process")
        return {**self.identity(), "epoch": self.epoch, "global_consumed": self.global_consumed(),
                "world_size": self.world_size, "samples_consumed": self.consumed, **self._state_extra()}

    def load_state_dict(self, state: dict) -> None:
        state = dict(state)
        if "global_consumed" not in state:  # the first release: per-rank counts, global batch = ranks x batch
            state["global_consumed"] = int(state["samples_consumed"]) * int(state["world_size"])
            state["global_batch"] = int(state["world_size"]) * int(state["batch_size"])
        mine = self.identity()
        diff = [k for k in mine if state.get(k) != mine[k]]
        if diff:
            what = ", ".join(f"{k}: saved {state.get(k)!r:.60} vs now {mine[k]!r:.60}" for k in diff)
            raise ResumeMismatch(f"cannot resume: the saved loader state belongs to another configuration ({what})")
        done, length = int(state["global_consumed"]), len(self) * self.world_size
        saved_world, saved_count = int(state.get("world_size", 1)), int(state.get("samples_consumed", 0))
        per_saved = self.global_batch // saved_world if self.global_batch % saved_world == 0 else 0
        implied = done if saved_world == 1 else (done // self.global_batch * per_saved if per_saved else -1)
        if implied != saved_count:
            raise ResumeMismatch(f"cannot resume: the saved loader state is inconsistent ({saved_count} samples "
                                 f"consumed on each of {saved_world} rank(s), {done} in all)")
        if not 0 <= done <= length or (self.world_size > 1 and done % self.global_batch):
            raise ResumeMismatch(f"cannot resume: the saved loader state has consumed {done} samples of an epoch of "
                                 f"{length} in global batches of {self.global_batch}")
        self.epoch = int(state["epoch"])
        self.consumed = done if self.world_size == 1 else done // self.global_batch * self.per_rank

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.consumed = epoch, 0

    def _note_worker(self, info) -> bool:
        """Mark a plain DataLoader worker's iteration (the parent's state_dict() then refuses); True when this
        process counts what it hands out itself (direct iteration)."""
        if info is not None and not self._driven:
            self._worker_flag.value = 1
        return info is None and not self._driven

    def _after_epoch(self, count_here: bool) -> None:
        if count_here:  # a whole epoch handed out: the next iteration starts the next one (as StreamingLoader)
            self.set_epoch(self.epoch + 1)

    def __getstate__(self):
        d = dict(self.__dict__)
        # shared with worker processes while they are being started (fork or spawn); a plain copy gets its own
        if multiprocessing.context.get_spawning_popen() is None:
            d["_worker_flag"] = None
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        if self._worker_flag is None:
            self._worker_flag = multiprocessing.RawValue("b", 0)
