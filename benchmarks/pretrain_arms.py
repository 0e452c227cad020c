"""Cost of one pre-training step of each renderer arm, side by side: VisionPAD's Gaussian splatting
(``decoder=gaussian``) and the UniPAD-style volume rendering (``decoder=volume``), the same encoder, data, losses
and recipe (the data-efficiency experiment's), each arm in its own process (its own peak RSS).

    python -m benchmarks.pretrain_arms --shards S [--steps 6] [--extra key=value ...]

Per arm: median seconds of a whole training step (forward, losses, backward, optimizer; the batch fetched
before the clock starts), the forward alone, and the peak RSS growth over the steps (MB, ``ru_maxrss`` after
the steps minus RSS before the first); the ratios are volume / gaussian.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from benchmarks.common import machine

ARMS = ("gaussian", "volume")

ONE = """
import json, resource, statistics, sys, time
import torch
from benchmarks.common import rss_mb
from visionpad.config import make_config
from visionpad.datasets import StreamingLoader
from visionpad.losses.pretrain import pretrain_losses
from visionpad.train import build
from visionpad.train.demo_recipe import DEMO_LOSS_PRESET, DEMO_RECIPE

arm, shards, steps, extra = sys.argv[1], sys.argv[2], int(sys.argv[3]), json.loads(sys.argv[4])
cfg = make_config("cpu-tiny", [*DEMO_RECIPE, f"decoder={arm}", *extra], loss_preset=DEMO_LOSS_PRESET)
torch.manual_seed(0)
model = build.pretrain_model(cfg).train()
opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
ds = build.dataset(cfg, shards, "train")
spec = build.loss_spec(cfg)
batches = []
for b in StreamingLoader(ds):
    batches.append(b)
    if len(batches) == steps + 2:
        break
base = rss_mb()
step_s, fwd_s = [], []
for i, batch in enumerate(batches):
    t0 = time.perf_counter()
    out = model(batch)
    t1 = time.perf_counter()
    L = pretrain_losses(spec, batch, out)
    opt.zero_grad()
    L["total"].backward()
    opt.step()
    t2 = time.perf_counter()
    if i >= 2:  # two warm-up steps
        step_s.append(t2 - t0)
        fwd_s.append(t1 - t0)
print(json.dumps({"step_s": statistics.median(step_s), "forward_s": statistics.median(fwd_s),
                  "peak_growth_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - base,
                  "params": sum(p.numel() for p in model.parameters()), "cameras": int(batch["images"].shape[1]),
                  "render_size": list(cfg.render_size), "vr_rays": cfg.vr_rays,
                  "samples_per_ray": cfg.vr_samples + cfg.vr_importance}))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", required=True)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--extra", nargs="*", default=[], help="config key=value for both arms")
    a = ap.parse_args(argv)
    res = {}
    for arm in ARMS:
        p = subprocess.run([sys.executable, "-c", ONE, arm, a.shards, str(a.steps), json.dumps(a.extra)],
                           capture_output=True, text=True, check=False)
        if p.returncode:
            raise SystemExit(p.stderr[-3000:])
        res[arm] = json.loads(p.stdout.strip().splitlines()[-1])
    g, v = res["gaussian"], res["volume"]
    print(f"machine: {machine()}; {a.steps} timed steps after 2 warm-up, cpu-tiny + the data-efficiency recipe "
          f"{' '.join(a.extra)}\n")
    print("| arm | step s | forward s | peak RSS growth MB | parameters |")
    print("|---|---|---|---|---|")
    for arm in ARMS:
        r = res[arm]
        what = (f"volume ({r['vr_rays']} rays/camera, {r['samples_per_ray']} samples/ray)" if arm == "volume"
                else "gaussian (every pixel)")
        print(f"| {what} | {r['step_s']:.3f} | {r['forward_s']:.3f} | {r['peak_growth_mb']:.0f} | {r['params']} |")
    print(f"\nvolume / gaussian: step time {v['step_s'] / g['step_s']:.2f}x, forward {v['forward_s'] / g['forward_s']:.2f}x, "
          f"peak RSS growth {v['peak_growth_mb'] / max(g['peak_growth_mb'], 1e-9):.2f}x")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
