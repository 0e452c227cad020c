"""``visionpad render``: rendered RGB (PNG) and expected depth (.npy, metres) per camera image, in one folder
per camera (``OUT/<channel>/<token>.png|.npy``), listed in ``OUT/index.csv`` (token, channel, timestamp,
scene, sample, files)."""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
import torch

from visionpad.io_utils import atomic_write_bytes, write_no_follow
from visionpad.render import covered_depth
from visionpad.safe_paths import safe_child

from ..datasets import StreamingLoader
from . import build
from .tasks.pretrain.evaluation import MIN_COVERAGE_ALPHA, load_model


@torch.no_grad()
def render_export(checkpoint, shards: str, out: str, split: str | None = None, max_samples: int | None = None,
                  progress=None) -> int:
    model, cfg = load_model(checkpoint)
    ds = build.dataset(cfg, shards, "evaluate", split=split)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    index = ["token,channel,timestamp_us,scene_name,sample_token,png,npy"]
    for i, batch in enumerate(StreamingLoader(ds)):
        o = model(batch, with_adjacent=False)
        for v, tok in enumerate(batch["token"][0]):
            ch = ds.channels[v]
            # names from the shards become paths only as checked names that stay under OUT
            png, npy = safe_child(out, ch, tok, suffix=".png"), safe_child(out, ch, tok, suffix=".npy")
            png.parent.mkdir(exist_ok=True)
            rgb = (o["color"][0, v].permute(1, 2, 0).clamp(0, 1).numpy()[..., ::-1] * 255 + 0.5).astype(np.uint8)
            write_no_follow(png, cv2.imencode(".png", rgb)[1].tobytes())
            d = covered_depth(o["expected_depth"][0, v, 0], o["alpha"][0, v, 0], MIN_COVERAGE_ALPHA)
            arr = io.BytesIO()
            np.save(arr, d.numpy().astype(np.float32), allow_pickle=False)
            write_no_follow(npy, arr.getvalue())
            index.append(f"{tok},{ch},{int(batch['timestamp_us'][0, v])},{batch['scene_name'][0]},"
                         f"{batch['sample_token'][0]},{ch}/{tok}.png,{ch}/{tok}.npy")
        if progress:
            progress()
        if max_samples and i + 1 >= max_samples:
            break
    atomic_write_bytes(out / "index.csv", ("\n".join(index) + "\n").encode())
    return len(index) - 1
