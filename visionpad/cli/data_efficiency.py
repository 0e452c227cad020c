"""The data-efficiency experiment in one command (the paper's protocol at CPU scale):

synth a v1.0-trainval world with all ten detection classes and its map expansion (and Occ3D labels for --task
occupancy) -> prep -> pre-train once on the train scenes (no labels) -> fine-tune --task (detection, occupancy, map)
at each label fraction from the pre-trained encoder and from scratch, for every seed -> DetectionEval / the Occ3D
mIoU / BEVFusion's map mIoU and UniAD's lanes IoU on the val scenes -> OUT/report.md (table, verdict per fraction),
OUT/nds_vs_labels.png or OUT/miou_vs_labels.png, OUT/results.json. Re-running continues where it stopped. OUT
defaults to runs/data_efficiency (detection), runs/data_efficiency_occupancy or runs/data_efficiency_map.
"""

from __future__ import annotations


def add_arguments(p):
    from visionpad.train.data_efficiency import ExperimentOptions

    d = ExperimentOptions()
    from visionpad.train.tasks import finetune_task_names

    p.add_argument("--task", default=d.task, choices=finetune_task_names())
    p.add_argument("--out", default=None, help="default runs/data_efficiency (detection), runs/data_efficiency_<task>")
    p.add_argument("--scenes", type=int, default=d.scenes, help="train + val scenes (a quarter are val)")
    p.add_argument("--seconds", type=float, default=d.seconds)
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--pretrain-steps", type=int, default=d.pretrain_steps)
    p.add_argument("--fractions", default=",".join(f"{f:g}" for f in d.fractions))
    p.add_argument("--seeds", default=",".join(map(str, d.seeds)))
    p.add_argument("--schedule", default=d.schedule, choices=["epochs", "steps", "converge"],
                   help="same epochs for every fraction (the paper's protocol: convergence speed at a short budget), "
                        "the same steps, or converge (a long budget, the checkpoint chosen on held-out train scenes, "
                        "early stopping: the accuracy at convergence; OUT/report_converge.md)")
    p.add_argument("--converge-steps", type=int, default=d.converge_steps)
    p.add_argument("--converge-eval-every", type=int, default=d.converge_eval_every)
    p.add_argument("--converge-patience", type=int, default=d.converge_patience)
    p.add_argument("--holdout-scenes", type=int, default=d.holdout_scenes,
                   help="--schedule converge: train scenes held out of every fine-tune to choose its checkpoint")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--arms", default=",".join(d.arms),
                   help="encoders fine-tuned, comma-separated: gs (VisionPAD pre-training), volume (the UniPAD-style "
                        "volume-rendering pre-training, decoder=volume), scratch")
    p.add_argument("--pretrain-scenes", default="",
                   help="unlabelled pre-training worlds of these sizes, comma-separated (e.g. 24,96,384): the labelled "
                        "world's generator with other scenes, each pre-trained under the budget rule and fine-tuned "
                        "beside scratch (the report's 'Pre-training on unlabelled scenes')")
    p.add_argument("--pretrain-steps-per-scene", type=float, default=d.pretrain_steps_per_scene,
                   help="budget rule of the unlabelled worlds: steps = this x scenes (0: --pretrain-steps over the "
                        "labelled world's train scenes)")
    p.add_argument("--budget-scenes", type=int, default=d.budget_scenes,
                   help="budget axis at fixed data: the unlabelled world of this many scenes ...")
    p.add_argument("--budget-steps", default="", help="... pre-trained for each of these step counts (comma-separated)")
    p.add_argument("overrides", nargs="*", help="config key=value overrides of every fine-tune")


def run(args) -> int:
    import sys

    from tqdm import tqdm

    from visionpad.config import ConfigError
    from visionpad.train.data_efficiency import ExperimentOptions, run_experiment, table, verdicts

    try:
        fr = tuple(float(x) for x in args.fractions.split(","))
        seeds = tuple(int(x) for x in args.seeds.split(","))
        arms = tuple(a.strip() for a in args.arms.split(",") if a.strip())
        pretrain_scenes = tuple(int(x) for x in args.pretrain_scenes.split(",") if x.strip())
        budget_steps = tuple(int(x) for x in args.budget_steps.split(",") if x.strip())
    except ValueError:
        print(f"error: --fractions, --seeds, --pretrain-scenes and --budget-steps are comma-separated numbers, got "
              f"{args.fractions!r} / {args.seeds!r} / {args.pretrain_scenes!r} / {args.budget_steps!r}", file=sys.stderr)
        return 2
    if not all(0 < f <= 1 for f in fr):
        print(f"error: every label fraction must be in (0, 1], got {fr}", file=sys.stderr)
        return 2
    out = args.out or ("runs/data_efficiency" if args.task == "detection" else f"runs/data_efficiency_{args.task}")
    opt = ExperimentOptions(out=out, task=args.task, scenes=args.scenes, seconds=args.seconds, width=args.width,
                            height=args.height, pretrain_steps=args.pretrain_steps, fractions=fr, seeds=seeds,
                            schedule=args.schedule, epochs=args.epochs, steps=args.steps, workers=args.workers, arms=arms,
                            converge_steps=args.converge_steps, converge_eval_every=args.converge_eval_every,
                            converge_patience=args.converge_patience, holdout_scenes=args.holdout_scenes,
                            pretrain_scenes=pretrain_scenes, pretrain_steps_per_scene=args.pretrain_steps_per_scene,
                            budget_scenes=args.budget_scenes, budget_steps=budget_steps,
                            finetune_overrides=ExperimentOptions().finetune_overrides + tuple(args.overrides))
    try:
        res = run_experiment(opt, stage=tqdm.write)
    except (ConfigError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from visionpad.train.tasks import get_task

    print("\n".join(table(res) + [""] + [v for m in get_task(opt.task).headline for v in verdicts(res, metric=m)]))
    print(f"report: {opt.out}/report{'_converge' if opt.schedule == 'converge' else ''}.md")
    return 0
