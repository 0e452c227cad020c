"""A torchrun worker for the two-agent test (``tests/train/test_elastic_agents.py``): pre-training with
``resume="auto"`` whose every optimizer step writes this rank's sample tokens, the step its attempt started after
and the world it ran in, one JSON line per step, to ``LOGS/<pid>.jsonl``.

  torchrun ... -m tests.train.elastic_worker SHARDS OUT LOGS PACE_S [key=value ...]

PACE_S: seconds each step is held after it is logged, so that a membership change lands mid-run on a tiny model.
"""

from __future__ import annotations

import json
import os
import sys
import time

import torch

from tests.train.test_elastic_runs import ELASTIC, RecordingTask
from visionpad.config import make_config
from visionpad.train.recipe import run_training


class AttemptLog(RecordingTask):
    """RecordingTask whose lines also name the attempt: the step it resumed from (the same on every rank of one
    attempt; a later attempt resumes from a later or equal checkpoint) and the wall time."""

    first = None
    pace_s = 0.0

    def on_step(self, step, total, record):
        if self.first is None:
            self.first = step - 1
        with open(self.log, "a") as f:
            f.write(json.dumps({"step": step, "tokens": self.tokens, "world": record["world_size"],
                                "accumulation": record["accumulation"], "resumed_from": self.first,
                                "rank": int(os.environ.get("RANK", "0")), "time": time.time()}) + "\n")
        self.tokens = []
        time.sleep(self.pace_s)


def main() -> None:
    shards, out, logs, pace, *extra = sys.argv[1:]
    torch.set_num_threads(1)
    task = AttemptLog(shards, f"{logs}/{os.getpid()}.jsonl")
    task.pace_s = float(pace)
    run_training(make_config("cpu-tiny", ELASTIC + ["threads=1", *extra]), task, out, resume="auto",
                 on_step=task.on_step)


if __name__ == "__main__":
    main()
