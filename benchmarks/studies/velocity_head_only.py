"""Can the velocity head learn motion from L_vel once the geometry is trained? Starts from a
pre-trained checkpoint, trains ONLY the velocity head on L_vel (every other weight frozen: the
image and photometric terms are switched off, and the paper's isolation keeps L_vel off the rest)
for --steps at each warp offset, then evaluates the velocity end-point error on held-out scenes.

  python -m benchmarks.studies.velocity_head_only --checkpoint C --shards S [--offsets 1,3,6 --steps 300]

BatchNorm running statistics of the frozen parts keep updating on the same training data, as in
pre-training. The zero-velocity baseline is what predicting no motion scores; below it means motion is learned.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

from benchmarks.common import machine

from visionpad.config import config_from_dict, make_config
from visionpad.train.tasks.pretrain.evaluation import evaluate
from visionpad.train.checkpoint import load_checkpoint
from visionpad.train.pretrain import run_pretrain


def head_only_config(base: dict, offset: int, steps: int, lr: float, overrides=()):
    """The checkpoint's config with everything but L_vel switched off; ``overrides`` ((key, text)
    pairs, parsed and typed like any ``key=value``) win over both."""
    cfg = config_from_dict(base)
    parsed = make_config(cfg.preset, [f"{k}={v}" for k, v in overrides])
    fixed = dict(warp_offset=offset, use_photometric=False, w_img=0.0, w_smooth=0.0, w_spatial=0.0, w_vel=1.0,
                 vel_isolated=True, offsets=(offset,), max_steps=steps, schedule_steps=steps, lr=lr, warmup_steps=10,
                 mask_ratio=0.0, preview_every=0, ckpt_every=0, train_split="mini_train")
    return dataclasses.replace(cfg, **{**fixed, **{k: getattr(parsed, k) for k, _ in overrides}})


def _with_fresh_head(src, dst):
    import torch

    from visionpad.train import build
    from visionpad.train.checkpoint import save_checkpoint

    ck = load_checkpoint(Path(src))
    torch.manual_seed(0)
    fresh = build.pretrain_model(config_from_dict(ck["config"])).state_dict()
    model = {k: fresh[k] if k.startswith("velocity_head.") else v for k, v in ck["model"].items()}
    save_checkpoint(Path(dst), {"model": model, "config": ck["config"]})


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--shards", required=True)
    ap.add_argument("--offsets", default="1,3,6")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--max-samples", type=int, default=None, help="held-out samples evaluated")
    ap.add_argument("--fresh-head", action="store_true", help="start from a newly initialised velocity head")
    ap.add_argument("--set", nargs="*", default=[], help="more config key=value for the head-only runs")
    a = ap.parse_args()
    base = load_checkpoint(Path(a.checkpoint))["config"]
    print(f"machine: {machine()}\ncheckpoint: {a.checkpoint}; velocity head only, {a.steps} steps, lr {a.lr}; "
          f"EPE on held-out mini_val; extra config: {' '.join(a.set) or 'none'}\n")
    print("| warp offset | dt | EPE moving m/s | zero baseline | EPE across heading m/s | zero baseline | EPE static m/s |")
    print("|---|---|---|---|---|---|---|")
    rows = [("before (checkpoint as is)", a.checkpoint)]
    with tempfile.TemporaryDirectory() as tmp:
        init = a.checkpoint
        if a.fresh_head:
            init = Path(tmp) / "fresh_head.pt"
            _with_fresh_head(a.checkpoint, init)
            rows.append(("before (fresh head)", init))
        for off in (int(x) for x in a.offsets.split(",")):
            out = Path(tmp) / f"off{off}"
            cfg = head_only_config(base, off, a.steps, a.lr, [kv.split("=", 1) for kv in a.set])
            run_pretrain(cfg, a.shards, str(out), init_checkpoint=init)
            rows.append((f"{off:+d}", out / "checkpoints" / "last.pt"))
        for name, ck in rows:
            v = evaluate(ck, a.shards, split="mini_val", max_samples=a.max_samples)["velocity"]
            f = lambda x: "n/a" if x is None else f"{x:.3f}"
            dt = f"{int(name) / 12:.3f} s" if name[0] in "+-" else "-"
            print(f"| {name} | {dt} | {f(v['epe_dynamic'])} | {f(v['epe_dynamic_zero_baseline'])} | {f(v['epe_across'])} "
                  f"| {f(v['epe_across_zero_baseline'])} | {f(v['epe_static'])} |", flush=True)


if __name__ == "__main__":
    main()
