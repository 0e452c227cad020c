"""``visionpad render``: rendered RGB (PNG) and expected depth (.npy, metres) per camera image."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from visionpad.datasets import AdjacentFrameDataset, StreamingLoader
from visionpad.train.evaluate import load_model


@torch.no_grad()
def render_export(checkpoint, shards: str, out: str, split: str | None = None, max_samples: int | None = None,
                  progress=None) -> int:
    model, cfg = load_model(checkpoint)
    ds = AdjacentFrameDataset(shards, shuffle=False, offsets=(1,), missing="mask", split=split, verify="size")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for i, batch in enumerate(StreamingLoader(ds)):
        o = model(batch, with_adjacent=False)
        for v, tok in enumerate(batch["token"][0]):
            rgb = (o["color"][0, v].permute(1, 2, 0).clamp(0, 1).numpy()[..., ::-1] * 255 + 0.5).astype(np.uint8)
            cv2.imwrite(str(out / f"{tok}.png"), rgb)
            d = torch.where(o["alpha"][0, v, 0] > 1e-3, o["expected_depth"][0, v, 0], torch.zeros(()))
            np.save(out / f"{tok}.npy", d.numpy().astype(np.float32))
            n += 1
        if progress:
            progress()
        if max_samples and i + 1 >= max_samples:
            break
    return n
