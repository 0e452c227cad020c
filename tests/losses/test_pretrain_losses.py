"""Terms of the pre-training objective (``visionpad.losses.pretrain``)."""

import pytest
import torch

from visionpad.config import make_config
from visionpad.losses.pretrain import lidar_depth_loss


def test_lidar_depth_loss_is_zero_at_the_target_and_l1_elsewhere():
    cfg = make_config("cpu-tiny", ["w_lidar_depth=1.0"])
    rng = torch.Generator().manual_seed(0)
    target = torch.where(torch.rand(2, 6, 9, 16, generator=rng) < 0.1, torch.rand(2, 6, 9, 16, generator=rng) * 40 + 2,
                         torch.zeros(()))
    pred = torch.where(target > 0, target, torch.full_like(target, 7.0)).unsqueeze(2).requires_grad_()
    out, batch = {"depth": pred, "alpha": torch.ones_like(pred)}, {"lidar_depth": target}
    assert lidar_depth_loss(batch, out, cfg.far).item() == pytest.approx(0.0, abs=1e-7)
    out2 = {"depth": pred + 1.5, "alpha": torch.ones_like(pred)}
    loss = lidar_depth_loss(batch, out2, cfg.far)
    assert loss.item() == pytest.approx(1.5, rel=1e-6)
    loss.backward()
    hit = (target > 0).unsqueeze(2)
    assert torch.all(pred.grad[~hit] == 0)
    assert torch.allclose(pred.grad[hit], torch.full_like(pred.grad[hit], 1.0 / int(hit.sum())))
    none = lidar_depth_loss({"lidar_depth": torch.zeros_like(target)}, out2, cfg.far)
    assert none.item() == 0.0 and none.requires_grad
