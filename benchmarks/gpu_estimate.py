"""What a GPU step of a preset will cost, estimated on the CPU without running it (results:
benchmarks/results/gpu.md). Nothing here is a GPU measurement: ``make gpu-check`` is what measures.

  python -m benchmarks.gpu_estimate [--presets light,paper]

Per preset at batch 1 (the preset's cameras, input size and grid), with every tensor a fake one (PyTorch's
``FakeTensorMode``: shapes and dtypes, no memory, no arithmetic):

* FLOPs of one training forward of the parts PyTorch's ``torch.utils.flop_counter.FlopCounterMode`` counts
  (convolutions and matrix products): the image backbone and neck, the view transform, the Gaussian decoder and the
  velocity head; a backward is counted as twice the forward (the usual rule for convolutions and matrix products).
  Not counted: element-wise work, the splatting rasterizer (its cost is per pixel and per Gaussian, not a matrix
  product) and the losses.
* Memory: the parameters (float32), their gradients and AdamW's two moments (4 x the parameters), and the tensors
  autograd saves for the backward of those parts (``saved_tensors_hooks``: the activations; views counted at their
  own size, so an upper bound), float32 and, with autocast, what bfloat16 would halve.
"""

from __future__ import annotations

import argparse
import json

import torch
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.common import machine

from visionpad.config import make_config
from visionpad.train import build

NUM_CAMERAS = 6   # the nuScenes rig the presets are sized for


def estimate(preset: str) -> dict:
    cfg = make_config(preset)
    saved = []

    def pack(t):
        saved.append(t.numel() * t.element_size())
        return t

    with FakeTensorMode(allow_non_fake_inputs=True):
        torch.manual_seed(0)
        model = build.pretrain_model(cfg).train()
        params = sum(p.numel() for p in model.parameters())
        W, H = cfg.input_size
        images = torch.rand(1, NUM_CAMERAS, 3, H, W)
        K = torch.eye(3).expand(1, NUM_CAMERAS, 3, 3).clone()
        K[..., 0, 0] = K[..., 1, 1] = float(W)
        K[..., 0, 2], K[..., 1, 2] = W / 2, H / 2
        T = torch.eye(4).expand(1, NUM_CAMERAS, 4, 4).clone()
        parts = {}
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            for name, fn in (("backbone + neck + view transform", lambda: model.encode(images, K, T)),):
                with FlopCounterMode(display=False) as fc:
                    volume = fn()
                parts[name] = fc.get_total_flops()
            with FlopCounterMode(display=False) as fc:
                model.decoder(volume)
            parts["Gaussian decoder"] = fc.get_total_flops()
            if model.velocity_head is not None:
                with FlopCounterMode(display=False) as fc:
                    model.velocity_head(volume)
                parts["velocity head"] = fc.get_total_flops()
    fwd = sum(parts.values())
    return {"preset": preset, "input_size": list(cfg.input_size), "grid_dims": list(cfg.grid_dims),
            "voxel_channels": cfg.voxel_channels, "cameras": NUM_CAMERAS, "parameters": params,
            "forward_flops": dict(parts), "forward_gflops": {k: v / 1e9 for k, v in parts.items()},
            "forward_gflops_total": fwd / 1e9,
            "train_step_gflops": 3 * fwd / 1e9,
            "param_state_gib": 4 * params * 4 / 2**30, "saved_activations_gib": sum(saved) / 2**30}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--presets", default="light,paper")
    a = ap.parse_args()
    rows = [estimate(p) for p in a.presets.split(",")]
    print(f"machine: {machine()} (estimates on fake tensors: no GPU ran)")
    print("| preset | input | grid | parameters | forward GFLOPs (backbone+neck+VT / decoder / velocity) | train step "
          "GFLOPs (3x) | params + grads + AdamW GiB | saved activations GiB (fp32, upper bound) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        f = r["forward_gflops"]
        print(f"| {r['preset']} | {r['cameras']} x {r['input_size'][0]}x{r['input_size'][1]} | "
              f"{'x'.join(map(str, r['grid_dims']))} x {r['voxel_channels']} | {r['parameters'] / 1e6:.1f} M | "
              + " / ".join(f"{v:,.0f}" for v in f.values())
              + f" | {r['train_step_gflops']:,.0f} | {r['param_state_gib']:.2f} | {r['saved_activations_gib']:.1f} |")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
