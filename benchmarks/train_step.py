"""Per-step time broken down by stage, and peak memory, for a preset (results: benchmarks/results/rendering.md).

  python -m benchmarks.train_step --shards S --preset cpu-tiny [--steps 5]
  python -m benchmarks.train_step --shards S --preset light --steps 1
  python -m benchmarks.train_step --shards S --task detection --preset cpu-tiny   # a detection (or map) fine-tune step
  python -m benchmarks.train_step --shards S --preset cpu-tiny --backends torch,cpp   # the rasterizer backends side by side

Stages: data (loader), backbone (+neck), view transform, decoder + render (current frame),
velocity warp + warped renders, losses, backward. Each preset runs in its own process for peak RSS.
Detection fine-tuning: data (key frames with boxes), encoder (backbone + neck + view transform), BEV
head, targets + losses, backward.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import torch

from benchmarks.common import machine, peak_rss_mb, rss_mb

from visionpad.config import make_config
from visionpad.datasets import AdjacentFrameDataset, AugmentConfig, StreamingLoader
from visionpad.losses.pretrain import pretrain_losses
from visionpad.train import build
from visionpad.train.recipe import to_device
from visionpad.train.tasks import fresh_model


def batches(ds, dev):
    """Batches on ``dev`` forever (the dataset restarts when it ends)."""
    while True:
        for batch in StreamingLoader(ds):
            yield to_device(batch, dev)


def one(preset, shards, steps):
    cfg = make_config(preset)
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    model = build.pretrain_model(cfg).to(dev).train()
    ds = AdjacentFrameDataset(shards, batch_size=1, verify="none", augment=AugmentConfig(mask_ratio=cfg.mask_ratio))
    times = {k: [] for k in ("data", "backbone", "view_transform", "decoder_render", "warp_render", "losses", "backward",
                             "total")}
    base = rss_mb()
    it = batches(ds, dev)
    # time the parts by wrapping the module methods the forward calls
    orig = {"warped": model.warped_renders}
    cur = {}

    def enc(images, K, T, mask=None):
        sync(); t = time.perf_counter()
        B, V = images.shape[:2]
        x = images.flatten(0, 1) if mask is None else images.flatten(0, 1) * mask.flatten(0, 1)
        f = model.neck(model.backbone(x), x.shape[-2:])
        sync(); cur["backbone"] = time.perf_counter() - t; t = time.perf_counter()
        vol = model.view_transform(f.reshape(B, V, *f.shape[1:]), cfg.feat_stride, T, K)
        sync(); cur["view_transform"] = time.perf_counter() - t
        cur["after_encode"] = time.perf_counter()
        return vol

    def warped(*a, **k):
        sync(); cur["before_warp"] = time.perf_counter()
        r = orig["warped"](*a, **k)
        sync(); cur["warp_render"] = time.perf_counter() - cur["before_warp"]
        return r

    model.encode, model.warped_renders = enc, warped
    for s in range(steps + 1):
        t0 = time.perf_counter()
        batch = next(it)
        t1 = time.perf_counter()
        with torch.autocast("cuda", dtype=torch.bfloat16) if dev.type == "cuda" else torch.autocast("cpu", enabled=False):
            out = model(batch)
            sync(); t2 = time.perf_counter()
            L = pretrain_losses(build.loss_spec(cfg), batch, out)
        sync(); t3 = time.perf_counter()
        L["total"].backward()
        sync(); t4 = time.perf_counter()
        model.zero_grad(set_to_none=True)
        if s == 0:
            continue  # warm-up
        times["data"].append(t1 - t0)
        times["backbone"].append(cur["backbone"])
        times["view_transform"].append(cur["view_transform"])
        times["decoder_render"].append(cur["before_warp"] - cur["after_encode"])
        times["warp_render"].append(cur["warp_render"])
        times["losses"].append(t3 - t2)
        times["backward"].append(t4 - t3)
        times["total"].append(t4 - t0)
    peak = (torch.cuda.max_memory_allocated() / 2**20) if dev.type == "cuda" else peak_rss_mb() - base
    return {"preset": preset, "device": str(dev), "steps": steps,
            **{k: statistics.median(v) for k, v in times.items()},
            "peak_mb": peak}


def _head_and_losses(task, cfg, model, dev):
    """(head(volume) -> outputs, losses(outputs, batch) -> dict) of a fine-tune task."""
    if task == "map":
        from visionpad.map.loss import map_losses

        return model.map_head, lambda out, b: map_losses(out, b["map"]["masks"], b["map"]["in_grid"],
                                                         cfg.map_focal_gamma, cfg.w_map)
    from visionpad.detection.targets import batch_targets

    return model.det_head, lambda out, b: model.det_head.losses(out, batch_targets(
        b["boxes"], cfg.grid_min, cfg.grid_max, cfg.grid_dims, cfg.det_min_overlap, cfg.det_min_radius, device=dev))


def one_finetune(preset, shards, steps, task="detection"):
    from visionpad.train.tasks import get_task

    cfg = make_config(preset, [f"task={task}", "init=scratch", "bev_flip=true", "bev_rot_deg=10"])
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    model = fresh_model(cfg).to(dev).train()
    head, task_losses = _head_and_losses(task, cfg, model, dev)
    ds = build.dataset(cfg, shards, "train", fields=get_task(task).dataset_fields(cfg), verify="none")
    times = {k: [] for k in ("data", "encoder", "head", "losses", "backward", "total")}
    base = rss_mb()
    it = batches(ds, dev)
    for s in range(steps + 1):
        t0 = time.perf_counter()
        batch = next(it)
        t1 = time.perf_counter()
        with torch.autocast("cuda", dtype=torch.bfloat16) if dev.type == "cuda" else torch.autocast("cpu", enabled=False):
            vol, _ = model.encode_batch(batch)
            sync(); t2 = time.perf_counter()
            out = head(vol)
            sync(); t3 = time.perf_counter()
            L = task_losses(out, batch)
        sync(); t4 = time.perf_counter()
        L["total"].backward()
        sync(); t5 = time.perf_counter()
        model.zero_grad(set_to_none=True)
        if s == 0:
            continue  # warm-up
        for k, v in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t5 - t0)):
            times[k].append(v)
    peak = (torch.cuda.max_memory_allocated() / 2**20) if dev.type == "cuda" else peak_rss_mb() - base
    return {"preset": preset, "task": task, "device": str(dev), "steps": steps,
            **{k: statistics.median(v) for k, v in times.items()}, "peak_mb": peak}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--shards", required=True)
    ap.add_argument("--preset", action="append")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--one", action="store_true")
    ap.add_argument("--task", default="pretrain", choices=["pretrain", "detection", "map"])
    ap.add_argument("--backends", default="auto", help="rasterizer backends to compare (VISIONPAD_RASTER_BACKEND)")
    a = ap.parse_args()
    if a.one:
        r = (one_finetune(a.preset[0], a.shards, a.steps, a.task) if a.task != "pretrain"
             else one(a.preset[0], a.shards, a.steps))
        print(json.dumps(r))
        return
    print(f"machine: {machine()}\n")
    if a.task != "pretrain":
        keys = ("data", "encoder", "head", "losses", "backward", "total")
        print("| task | preset | device | " + " | ".join(f"{k} s" for k in keys) + " | peak MB |")
        print("|---|---|---|" + "---|" * len(keys) + "---|")
        for p in a.preset or ["cpu-tiny"]:
            r = subprocess.run([sys.executable, "-m", "benchmarks.train_step", "--shards", a.shards, "--preset", p,
                                "--steps", str(a.steps),
                                "--one", "--task", a.task], capture_output=True, text=True)
            if r.returncode:
                print(f"| {a.task} | {p} | failed: {r.stderr[-200:]!r} |")
                continue
            d = json.loads(r.stdout.strip().splitlines()[-1])
            print(f"| {a.task} | {p} | {d['device']} | " + " | ".join(f"{d[k]:.3f}" for k in keys) + f" | {d['peak_mb']:.0f} |")
        return
    print("| preset | backend | device | data s | backbone s | view transform s | decoder+render s | warp+render s | "
          "losses s | backward s | total s | peak MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    import os

    for p in a.preset or ["cpu-tiny"]:
        totals = {}
        for be in a.backends.split(","):
            r = subprocess.run([sys.executable, "-m", "benchmarks.train_step", "--shards", a.shards, "--preset", p,
                                "--steps", str(a.steps), "--one"], capture_output=True, text=True,
                               env=dict(os.environ, VISIONPAD_RASTER_BACKEND=be))
            if r.returncode:
                print(f"| {p} | {be} | failed: {r.stderr[-200:]!r} |")
                continue
            d = json.loads(r.stdout.strip().splitlines()[-1])
            totals[be] = d["total"]
            print(f"| {p} | {be} | {d['device']} | " + " | ".join(f"{d[k]:.3f}" for k in (
                "data", "backbone", "view_transform", "decoder_render", "warp_render", "losses", "backward", "total"))
                + f" | {d['peak_mb']:.0f} |")
        if "torch" in totals and "cpp" in totals:
            print(f"| {p} | step speed-up cpp vs torch | {totals['torch'] / totals['cpp']:.2f}x |")


if __name__ == "__main__":
    main()
