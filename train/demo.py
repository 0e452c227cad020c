"""``visionpad demo``: synth -> prep -> pre-train cpu-tiny -> evaluate trained vs untrained -> report.md."""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from visionpad.config import make_config
from visionpad.io_utils import atomic_write_json
from visionpad.machine import machine_description
from visionpad.losses.pretrain import pretrain_losses
from visionpad.synth import SynthOptions, generate, world_matches

from ..datasets import StreamingLoader
from ..prep import PrepOptions, run_prep
from ..prep.run import format_summary
from . import build
from .checkpoint import save_checkpoint
from .tasks.pretrain.evaluation import evaluate, load_model
from .pretrain import run_pretrain
from .tasks.pretrain.pictures import compare_grids, preview_grid, write_png
from .demo_recipe import DEMO_LOSS_PRESET, DEMO_RECIPE
from .demo_report import plot_losses, write_report

logger = logging.getLogger(__name__)


# The pre-training recipe from scratch on 2 CPU cores, of the demo and the data-efficiency experiment:
# * the public code's loss weights (0.15, 0.1, 10, smoothness 1e-3): the photometric term must dominate for geometry
#   to appear within minutes (README, benchmarks/results/pretraining.md);
# * no backbone-input masking: the paper's 32 px patches at 160x90 hide 30 % of each image in 4-5 blocks of 1/15 of
#   the frame (at the paper's 1600x900 they are 1/1450), and from scratch in 1200 steps that costs depth: held-out
#   AbsRel 0.2186 / 0.2264 without vs 0.2215 / 0.2355 with, seeds 0 / 1 (benchmarks/results/pretraining.md).


@dataclass
class DemoOptions:
    out: str = "runs/demo"
    scenes: int = 10
    seconds: float = 4.0
    width: int = 160
    height: int = 90
    cross_traffic: int = 0               # vehicles per scene on a crossing side street (synth option)
    seed: int = 0
    steps: int = 1200                    # AbsRel ratio 0.473 / 0.520 / 0.478 (seeds 0-2, benchmarks/results/pretraining.md)
    workers: int = 2
    loss_preset: str = DEMO_LOSS_PRESET
    overrides: tuple = ()


class _NoBar:
    """The progress bar of a caller that shows none."""

    n = 0

    def update(self, k=1):
        self.n += k

    def set_postfix(self, *a, **k):
        pass

    def refresh(self):
        pass

    def close(self):
        pass


def heldout_before_after(out: Path, checkpoints, shards: str, split: str) -> Path:
    """The first sample of ``split`` (never trained on) previewed by each checkpoint, side by side."""
    grids = []
    for name, ck in checkpoints:
        model, cfg = load_model(ck)
        ds = build.dataset(cfg, shards, "view", split=split)
        batch = next(iter(StreamingLoader(ds)))
        with torch.no_grad():
            o = model(batch)
            diag = {}
            pretrain_losses(build.loss_spec(cfg), batch, o, diag)
            o = {**o, **diag}  # the photometric residual, for the picture
        grids.append(preview_grid(batch, o, cfg, ds.channels, f"{name}: held-out {batch['scene_name'][0]} "
                                                               f"{batch['sample_token'][0][:8]}"))
    path = out / "heldout_before_after.png"
    write_png(path, compare_grids(grids))
    return path


def run_demo(opt: DemoOptions, on_stage=None, on_step=None, bar=None) -> dict:
    """``on_stage(text)`` gets one line per stage; ``bar(desc, total, unit)`` makes each stage's progress bar
    (tqdm's signature) when that stage starts; ``on_step`` is called after every training step."""
    out = Path(opt.out)
    stage = on_stage or (lambda s: logger.info("%s", s))
    make_bar = bar or (lambda desc, total, unit: _NoBar())
    root, shards = out / "data" / "synth", out / "data" / "shards"
    times = {}
    sopt = SynthOptions(out=str(root), scenes=opt.scenes, seconds=opt.seconds, width=opt.width, height=opt.height,
                        seed=opt.seed, cross_traffic=opt.cross_traffic, occ3d=False, workers=opt.workers)
    t0 = time.time()
    if world_matches(root, sopt):
        stage(f"synth: reusing {root}")
        times["synth"] = None
    else:
        b = make_bar("synth", opt.scenes, "scene")
        generate(sopt, progress=lambda: b.update(1))
        b.close()
        times["synth"] = time.time() - t0
        stage(f"synth: {opt.scenes} scenes x {opt.seconds} s at {opt.width}x{opt.height} in {times['synth']:.0f} s")
    t0 = time.time()
    b = make_bar("prep", None, "img")
    summary = run_prep(PrepOptions(dataroot=str(root), out=str(shards), workers=opt.workers, shard_size_mb=2.0),
                       progress=b.update)
    b.close()
    times["prep"] = time.time() - t0
    stage(f"prep: {format_summary(summary)}")
    cfg = make_config("cpu-tiny", ["train_split=mini_train", f"max_steps={opt.steps}", f"schedule_steps={opt.steps}",
                                   f"seed={opt.seed}", *DEMO_RECIPE] + list(opt.overrides), loss_preset=opt.loss_preset)
    run_dir = out / "run"
    torch.manual_seed(cfg.seed)
    save_checkpoint(out / "untrained.pt", {"model": build.pretrain_model(cfg).state_dict(), "config": cfg.to_dict()})
    last = run_dir / "checkpoints" / "last.pt"
    resume = last.exists()
    b = make_bar("pretrain", opt.steps, "step")

    def step_bar(step, total, rec):
        b.n = step
        b.set_postfix({k: f"{rec[k]:.4f}" for k in ("total", "img", "vel", "pc") if k in rec}, refresh=False)
        b.refresh()
        if on_step:
            on_step(step, total, rec)

    t0 = time.time()
    # a run folder without last.pt holds at most an interrupted start (nothing to resume): overwrite it
    s = run_pretrain(cfg, str(shards), str(run_dir), resume=resume, on_step=step_bar, overwrite=True)
    b.close()
    times["pretrain"] = time.time() - t0
    train_s = s["elapsed_s"]
    stage(f"pretrain: cpu-tiny, {s['steps']} steps, {train_s:.0f} s of training"
          + (f" (resumed at step {s['resumed_from']}; {times['pretrain']:.0f} s in this call)"
             if s["resumed_from"] is not None else ""))
    t0 = time.time()
    b = make_bar("evaluate", None, "sample")
    untrained = evaluate(out / "untrained.pt", str(shards), split="mini_val", progress=lambda: b.update(1))
    trained = evaluate(last, str(shards), split="mini_val", progress=lambda: b.update(1))
    b.close()
    heldout_before_after(out, [("untrained", out / "untrained.pt"), ("pre-trained", last)], str(shards), "mini_val")
    times["evaluate"] = time.time() - t0
    stage(f"evaluate: held-out AbsRel (LiDAR) {trained['depth_lidar']['metric']['abs_rel']:.4f} pre-trained vs "
          f"{untrained['depth_lidar']['metric']['abs_rel']:.4f} untrained, {times['evaluate']:.0f} s")
    atomic_write_json(out / "metrics_untrained.json", untrained)
    atomic_write_json(out / "metrics_trained.json", trained)
    plot_losses(run_dir / "metrics.jsonl", out / "loss_curve.png")
    info = {**asdict(opt), "steps": s["steps"], "train_seconds": train_s, "resumed_from": s["resumed_from"],
            "stage_seconds": times, "machine": machine_description()}
    report = write_report(out, info, untrained, trained)
    return {"report": str(report), "untrained": untrained, "trained": trained, "train_seconds": train_s,
            "stage_seconds": times}
