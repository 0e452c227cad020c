"""pretrain and finetune under torch.distributed (gloo, 2 processes, as torchrun would start it): DDP keeps the
replicas identical and every rank finishes."""

import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from visionpad.train.checkpoint import load_checkpoint

from tests.train.test_pretrain import TINY


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank, world, port, shards, out, task="pretrain"):
    os.environ.update(WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    from visionpad.config import make_config
    from visionpad.train.finetune import run_finetune
    from visionpad.train.pretrain import run_pretrain

    import torch.distributed as dist

    if task == "pretrain":
        summary = run_pretrain(make_config("cpu-tiny", TINY + ["max_steps=3", "preview_every=0"]), shards, out)
    else:
        from tests.train.test_finetune import det_cfg

        summary = run_finetune(det_cfg(["preview_every=0"], steps=3), shards, out)
    dist.barrier()
    dist.destroy_process_group()
    with open(f"{out}/done{rank}", "w") as f:
        json.dump(summary["param_checksum"], f)


@pytest.mark.slow
@pytest.mark.parametrize("task", ["pretrain", "detection"])
def test_two_ranks_gloo(task, shards, det_shards, tmp_path):
    out = tmp_path / "ddp"
    src = shards if task == "pretrain" else det_shards
    ctx = mp.start_processes(_rank, args=(2, _port(), str(src), str(out), task), nprocs=2, join=False,
                             start_method="spawn")
    while not ctx.join(timeout=300):
        pass
    sums = [json.loads((out / f"done{r}").read_text()) for r in range(2)]
    assert sums[0] == sums[1]  # DDP kept the replicas identical
    recs = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == [1, 2, 3]
    ck = load_checkpoint(out / "checkpoints" / "last.pt")
    assert ck["step"] == 3 and ck["data"]["world_size"] == 2
