"""The README's main job, end to end on the embedded synthetic world:

synth a small world -> prep to Arrow shards -> pre-train cpu-tiny -> evaluate the trained model and the
same model untrained on held-out scenes -> OUT/report.md with the loss curve, labelled previews (a
held-out sample before and after training) and the depth/velocity metrics side by side, and the time
of each stage. On an idle 2-core machine it took 7 min with the compiled CPU rasterizer (world 2, 2026-12-17:
synth 167 s, pre-training 243 s) and 14.5 min with the PyTorch one (world 1), the rest under a minute.
Re-running reuses the world and shards and resumes training.
"""

from __future__ import annotations

from tqdm import tqdm

from visionpad.train.demo import DemoOptions


def add_arguments(p):
    d = DemoOptions()
    p.add_argument("--out", default=d.out)
    p.add_argument("--scenes", type=int, default=d.scenes)
    p.add_argument("--seconds", type=float, default=d.seconds)
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--cross-traffic", type=int, default=d.cross_traffic,
                   help="vehicles per scene crossing ahead on a side street (synth option)")
    p.add_argument("--steps", type=int, default=d.steps, help="pre-training steps")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--loss-preset", default=d.loss_preset, help="paper | released-code (default, see README)")
    p.add_argument("overrides", nargs="*", help="config key=value overrides for pre-training")


def run(args) -> int:
    from visionpad.train.demo import run_demo

    opt = DemoOptions(out=args.out, scenes=args.scenes, seconds=args.seconds, width=args.width, height=args.height,
                      cross_traffic=args.cross_traffic,
                      seed=args.seed, steps=args.steps, workers=args.workers, loss_preset=args.loss_preset,
                      overrides=tuple(args.overrides))
    res = run_demo(opt, on_stage=lambda s: tqdm.write(s),
                   bar=lambda desc, total, unit: tqdm(desc=desc, total=total, unit=unit))
    from visionpad.train.tasks.pretrain.evaluation import format_table

    print("untrained:\n" + format_table(res["untrained"]))
    print("pre-trained:\n" + format_table(res["trained"]))
    print(f"report: {res['report']}")
    return 0
