"""``visionpad demo``: synth -> prep -> pre-train cpu-tiny -> evaluate trained vs untrained -> report.md."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from visionpad.config import make_config
from visionpad.io_utils import atomic_write_json
from visionpad.model import VisionPAD
from visionpad.prep import PrepOptions, run_prep
from visionpad.synth import SynthOptions, generate
from visionpad.train.checkpoint import save_checkpoint
from visionpad.train.evaluate import evaluate
from visionpad.train.pretrain import run_pretrain
from visionpad.train.report import machine_description, plot_losses, write_report

logger = logging.getLogger(__name__)


# No backbone-input masking in the demo: the paper's 32 px patches at 160x90 hide 30 % of each image in
# 4-5 blocks of 1/15 of the frame (at the paper's 1600x900 they are 1/1450), and from scratch in 1200 steps
# that costs depth: held-out AbsRel 0.2186 / 0.2264 without vs 0.2215 / 0.2355 with, seeds 0 / 1 (RESULTS.md).
DEMO_RECIPE = ("mask_ratio=0",)


@dataclass
class DemoOptions:
    out: str = "runs/demo"
    scenes: int = 10
    seconds: float = 4.0
    width: int = 160
    height: int = 90
    cross_traffic: int = 0               # vehicles per scene on a crossing side street (synth option)
    seed: int = 0
    steps: int = 1200                    # 10.5-14.5 min on 2 cores; AbsRel ratio 0.473 / 0.520 / 0.478 (seeds 0-2)
    workers: int = 2
    # From scratch on 2 CPU cores the photometric term must dominate for geometry to appear within
    # minutes; the public code's weights (0.15, 0.1, 10, smoothness 1e-3) do that (README, RESULTS.md).
    loss_preset: str = "released-code"
    overrides: tuple = ()


def _synth_done(root: Path, opt: SynthOptions) -> bool:
    readme = root / "visionpad_gt" / "README.json"
    if not readme.exists():
        return False
    # options added later default to the value that reproduces worlds written before them
    # (worlds written before the occ3d option have no gts/)
    saved = {**json.loads(json.dumps(asdict(SynthOptions(out="")))), "occ3d": False,
             **json.loads(readme.read_text())["options"]}
    mine = json.loads(json.dumps(asdict(opt)))
    same = lambda d: {k: v for k, v in d.items() if k not in ("workers", "out")}  # neither changes the world
    return same(saved) == same(mine)


def run_demo(opt: DemoOptions, on_stage=None, on_step=None) -> dict:
    out = Path(opt.out)
    stage = on_stage or (lambda s: logger.info("%s", s))
    root, shards = out / "data" / "synth", out / "data" / "shards"
    sopt = SynthOptions(out=str(root), scenes=opt.scenes, seconds=opt.seconds, width=opt.width, height=opt.height,
                        seed=opt.seed, cross_traffic=opt.cross_traffic, occ3d=False, workers=opt.workers)
    if _synth_done(root, sopt):
        stage(f"synth: reusing {root}")
    else:
        stage(f"synth: {opt.scenes} scenes x {opt.seconds} s at {opt.width}x{opt.height}")
        generate(sopt)
    stage("prep: nuScenes layout -> Arrow shards")
    summary = run_prep(PrepOptions(dataroot=str(root), out=str(shards), workers=opt.workers, shard_size_mb=2.0))
    stage(f"prep: {summary}")
    cfg = make_config("cpu-tiny", ["train_split=mini_train", f"max_steps={opt.steps}", f"schedule_steps={opt.steps}",
                                   f"seed={opt.seed}", *DEMO_RECIPE] + list(opt.overrides), loss_preset=opt.loss_preset)
    run_dir = out / "run"
    torch.manual_seed(cfg.seed)
    save_checkpoint(out / "untrained.pt", {"model": VisionPAD(cfg).state_dict(), "config": cfg.to_dict()})
    last = run_dir / "checkpoints" / "last.pt"
    resume = last.exists()
    stage(f"pretrain: cpu-tiny, {opt.steps} steps{' (resuming)' if resume else ''}")
    t0 = time.time()
    # a run folder without last.pt holds at most an interrupted start (nothing to resume): overwrite it
    run_pretrain(cfg, str(shards), str(run_dir), resume=resume, on_step=on_step, overwrite=True)
    train_s = time.time() - t0
    stage("evaluate: untrained vs pre-trained on held-out mini_val scenes")
    untrained = evaluate(out / "untrained.pt", str(shards), split="mini_val")
    trained = evaluate(last, str(shards), split="mini_val")
    atomic_write_json(out / "metrics_untrained.json", untrained)
    atomic_write_json(out / "metrics_trained.json", trained)
    plot_losses(run_dir / "metrics.jsonl", out / "loss_curve.png")
    info = {**asdict(opt), "steps": opt.steps, "train_seconds": train_s, "machine": machine_description()}
    report = write_report(out, info, untrained, trained)
    stage(f"report: {report}")
    return {"report": str(report), "untrained": untrained, "trained": trained, "train_seconds": train_s}
