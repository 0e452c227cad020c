"""The compiled CPU compositor: chosen by 'auto' where it builds, a clean fallback where it cannot, and the same
model renders and gradients as the PyTorch compositor (the per-case comparisons run in test_rasterize.py)."""

import logging

import pytest
import torch

from visionpad.render import compiled, rasterize
from tests.render.helpers import random_scene


def test_auto_falls_back_with_one_notice_and_cpp_is_refused_when_it_cannot_build(monkeypatch, caplog):
    monkeypatch.setattr(compiled, "SOURCE", compiled.SOURCE.with_name("missing.cpp"))
    monkeypatch.setattr(compiled, "_STATE", {})
    monkeypatch.delenv("VISIONPAD_RASTER_BACKEND", raising=False)
    scene = random_scene(0, N=10)
    with caplog.at_level(logging.WARNING, "visionpad.render.compiled"):
        a = rasterize(*scene, tile_size=4)                       # auto: the PyTorch compositor
        rasterize(*scene, tile_size=4)
    notices = [r for r in caplog.records if "unavailable" in r.getMessage()]
    assert len(notices) == 1 and "using the PyTorch compositor" in notices[0].getMessage()
    b = rasterize(*scene, tile_size=4, backend="torch")
    assert torch.equal(a.color, b.color)
    with pytest.raises(compiled.BackendUnavailable, match="backend 'cpp' is unavailable"):
        rasterize(*scene, backend="cpp")
    with pytest.raises(ValueError, match="backend must be one of"):
        rasterize(*scene, backend="gpu")


def test_the_model_renders_and_learns_the_same_with_either_compositor(shards):
    if compiled.extension() is None:
        pytest.skip("the compiled CPU compositor cannot be built here")
    from visionpad.config import make_config
    from visionpad.datasets import AdjacentFrameDataset, collate
    from visionpad.model import VisionPAD

    tiny = ["input_size=(64,36)", "render_size=(32,18)", "grid_dims=(12,12,3)", "voxel_channels=8", "feat_channels=8",
            "vel_hidden=8", "gs_hidden=16"]
    batch = collate([next(iter(AdjacentFrameDataset(str(shards), shuffle=False, offsets=(1,))))])
    res = {}
    for be in ("torch", "cpp"):
        torch.manual_seed(0)
        m = VisionPAD(make_config("cpu-tiny", tiny + [f"raster_backend={be}"])).eval()
        o = m(batch)
        (o["color"].mean() + o["expected_depth"].mean() * 1e-2 + o["warped_color"].mean()).backward()
        res[be] = (o, {n: p.grad for n, p in m.named_parameters() if p.grad is not None})
    (ot, gt), (oc, gc) = res["torch"], res["cpp"]
    for k in ("color", "depth", "alpha", "warped_color"):
        torch.testing.assert_close(oc[k], ot[k], rtol=1e-4, atol=1e-5)
    assert gt.keys() == gc.keys()
    for n in gt:
        torch.testing.assert_close(gc[n], gt[n], rtol=1e-3, atol=1e-6, msg=n)
