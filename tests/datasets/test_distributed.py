"""A real 2-process gloo run under torch.distributed: equal steps on every rank, no hang."""

import json
import socket

import pytest
import torch
import torch.multiprocessing as mp


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank, world, port, shards, out):
    import torch.distributed as dist

    from visionpad.datasets import AdjacentFrameDataset, StreamingLoader

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world,
                            timeout=__import__("datetime").timedelta(seconds=60))
    ds = AdjacentFrameDataset(shards, batch_size=2, seed=4, verify="none")  # rank/world from torch.distributed
    steps, seen = 0, []
    for epoch in range(2):
        for b in StreamingLoader(ds, num_workers=1):
            t = torch.ones(1)
            dist.all_reduce(t)  # what DDP does every step: hangs if a rank has fewer steps
            steps += 1
            seen += b["sample_token"]
    total = torch.tensor([steps])
    dist.all_reduce(total)
    with open(f"{out}/rank{rank}.json", "w") as f:
        json.dump({"rank": ds.rank, "world": ds.world_size, "steps": steps, "total": int(total), "seen": seen}, f)
    dist.destroy_process_group()


@pytest.mark.slow
def test_two_process_gloo(shards, tmp_path):
    ctx = mp.start_processes(_worker, args=(2, _free_port(), str(shards), str(tmp_path)), nprocs=2, join=False,
                             start_method="spawn")
    while not ctx.join(timeout=120):
        pass
    r = [json.loads((tmp_path / f"rank{i}.json").read_text()) for i in range(2)]
    assert [x["rank"] for x in r] == [0, 1] and all(x["world"] == 2 for x in r)
    assert r[0]["steps"] == r[1]["steps"] > 0 and r[0]["total"] == 2 * r[0]["steps"]
    from visionpad.datasets import AdjacentFrameDataset

    n = AdjacentFrameDataset(str(shards), verify="none").num_samples
    assert len(set(r[0]["seen"][: len(r[0]["seen"]) // 2]) | set(r[1]["seen"][: len(r[1]["seen"]) // 2])) == n
