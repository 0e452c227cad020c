"""The GPU page's estimates (benchmarks/gpu_estimate.py) count on fake tensors what real ones count: on cpu-tiny,
where the forward can run, the FLOPs of each part and the parameter count equal a real forward's."""

import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.gpu_estimate import NUM_CAMERAS, estimate
from visionpad.config import make_config
from visionpad.train import build


def test_fake_tensor_estimate_equals_a_real_forward_on_cpu_tiny():
    est = estimate("cpu-tiny")
    cfg = make_config("cpu-tiny")
    torch.manual_seed(0)
    model = build.pretrain_model(cfg).train()
    W, H = cfg.input_size
    K = torch.eye(3).expand(1, NUM_CAMERAS, 3, 3).clone()
    K[..., 0, 0] = K[..., 1, 1] = float(W)
    K[..., 0, 2], K[..., 1, 2] = W / 2, H / 2
    T = torch.eye(4).expand(1, NUM_CAMERAS, 4, 4).clone()
    with FlopCounterMode(display=False) as fc:
        volume = model.encode(torch.rand(1, NUM_CAMERAS, 3, H, W), K, T)
    enc = fc.get_total_flops()
    with FlopCounterMode(display=False) as fc:
        model.decoder(volume)
    dec = fc.get_total_flops()
    assert est["parameters"] == sum(p.numel() for p in model.parameters())
    assert est["forward_flops"]["backbone + neck + view transform"] == enc
    assert est["forward_flops"]["Gaussian decoder"] == dec
    assert enc > 0 and est["train_step_gflops"] == 3 * est["forward_gflops_total"]
    assert est["saved_activations_gib"] > 0
