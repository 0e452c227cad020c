"""The data-efficiency experiment in one command (the paper's protocol):

on your shards: --shards S fine-tunes --task at each label fraction of S's train split (--train-split) from every
encoder you name (--arm NAME=CHECKPOINT, an export, or --arm NAME=backbone_init=FILE for an ImageNet start;
--pretrain-shards U pre-trains the arm 'pt' on U first, --pretrain-recipe) and from scratch, for every seed, and
scores each on S's val split (--eval-split). Without --shards: a v1.0-trainval synthetic world with all ten
detection classes and its map expansion (and Occ3D labels for --task occupancy) -> prep -> pre-train once on the
train scenes (no labels) -> the same grid. Either way: DetectionEval / the Occ3D mIoU / BEVFusion's map mIoU and
UniAD's lanes IoU -> OUT/report.md (tables; per fraction the paired difference to scratch with its bootstrap
interval over val frames and seeds, and the verdict it gives), OUT/<metric>_vs_labels.png, OUT/results.json.

Every piece (world, shards, pre-training, fine-tune, score) is kept under the key of what made it (config, code
version, data fingerprint) and re-made when that differs; re-running continues where it stopped. The fine-tunes are
independent runs: --executor ray runs each as a Ray task (--ray-cpus / --ray-gpus a run, a lost worker's run is run
again); --plan FILE writes one command line per missing run for a job array (SLURM or any scheduler), each with
--only TAG, and --gather then builds the report from the finished runs. OUT defaults to runs/data_efficiency
(detection), runs/data_efficiency_occupancy or runs/data_efficiency_map.
"""

from __future__ import annotations

import argparse


class SortedAppend(argparse.Action):
    """A repeatable option whose values are kept sorted: the arms are one set, whatever order they were typed in."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, sorted([*(getattr(namespace, self.dest) or []), values]))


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
    p.add_argument("--arms", default=None,
                   help="built-in encoders fine-tuned, comma-separated: gs (VisionPAD pre-training on the train "
                        "scenes), volume (the UniPAD-style volume-rendering pre-training, decoder=volume), scratch "
                        "(default: gs,scratch; with --shards: scratch)")
    p.add_argument("--shards", default="", help="your shard folder (default: the synthetic world)")
    p.add_argument("--train-split", default=d.train_split, help="the split the label fractions are drawn from")
    p.add_argument("--eval-split", default=d.eval_split, help="the split every fine-tune is scored on")
    p.add_argument("--arm", action=SortedAppend, default=[], metavar="NAME=SOURCE",
                   help="an encoder to fine-tune beside scratch (repeatable): NAME=CHECKPOINT (a pre-training "
                        "checkpoint or an export) or NAME=backbone_init=FILE (an ImageNet ConvNeXt)")
    p.add_argument("--pretrain-shards", action=SortedAppend, default=[], metavar="U",
                   help="pre-train the arm 'pt' on this shard folder first (its train split; --pretrain-recipe, "
                        "--pretrain-preset, --pretrain-steps); one folder: several dataroots become one with prep --dataroot A "
                        "--dataroot B (or --collection)")
    p.add_argument("--pretrain-recipe", default=d.pretrain_recipe, help="measured | paper (visionpad pretrain --recipe)")
    p.add_argument("--pretrain-preset", default=d.pretrain_preset, help="the pre-training's size preset")
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads of every fine-tune (0: the machine's "
                   "rule); the same threads give the same numbers")
    p.add_argument("--executor", default="local", choices=["local", "ray"])
    p.add_argument("--ray-address", default=None, help="--executor ray: the cluster (default: RAY_ADDRESS, else local)")
    p.add_argument("--ray-cpus", type=float, default=1.0, help="--executor ray: CPUs a fine-tune asks for")
    p.add_argument("--ray-gpus", type=float, default=0.0, help="--executor ray: GPUs a fine-tune asks for")
    p.add_argument("--plan", default=None, metavar="FILE",
                   help="prepare data and pre-trainings, then write one command line per missing fine-tune to FILE")
    p.add_argument("--only", default=None, metavar="TAG", help="run the one fine-tune TAG of the grid (a plan's line)")
    p.add_argument("--gather", action="store_true", help="the report from the finished fine-tunes (after a plan)")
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


class UsageError(ValueError):
    """A flag's value that the experiment cannot take (the one line the command prints)."""


def options_from(args):
    """The ExperimentOptions of the command line (UsageError naming the flag)."""
    from visionpad.train.data_efficiency import ExperimentOptions

    try:
        fr = tuple(float(x) for x in args.fractions.split(","))
        seeds = tuple(int(x) for x in args.seeds.split(","))
        arms = tuple(a.strip() for a in (args.arms or ("scratch" if args.shards else "gs,scratch")).split(",")
                     if a.strip())
        pretrain_scenes = tuple(int(x) for x in args.pretrain_scenes.split(",") if x.strip())
        budget_steps = tuple(int(x) for x in args.budget_steps.split(",") if x.strip())
    except ValueError:
        raise UsageError(f"--fractions, --seeds, --pretrain-scenes and --budget-steps are comma-separated numbers, got "
                         f"{args.fractions!r} / {args.seeds!r} / {args.pretrain_scenes!r} / {args.budget_steps!r}") from None
    if not all(0 < f <= 1 for f in fr):
        raise UsageError(f"every label fraction must be in (0, 1], got {fr}")
    specs = []
    for a in args.arm:
        name, eq, source = a.partition("=")
        if not eq or not name or not source:
            raise UsageError(f"--arm expects NAME=CHECKPOINT or NAME=backbone_init=FILE, got {a!r}")
        specs.append((name, source))
    if sum(bool(x) for x in (args.plan, args.only, args.gather)) > 1:
        raise UsageError("--plan, --only and --gather are steps apart: give one of them")
    out = args.out or ("runs/data_efficiency" if args.task == "detection" else f"runs/data_efficiency_{args.task}")
    return ExperimentOptions(out=out, task=args.task, scenes=args.scenes, seconds=args.seconds, width=args.width,
                             height=args.height, pretrain_steps=args.pretrain_steps, fractions=fr, seeds=seeds,
                             schedule=args.schedule, epochs=args.epochs, steps=args.steps, workers=args.workers,
                             arms=arms, converge_steps=args.converge_steps, converge_eval_every=args.converge_eval_every,
                             converge_patience=args.converge_patience, holdout_scenes=args.holdout_scenes,
                             pretrain_scenes=pretrain_scenes, pretrain_steps_per_scene=args.pretrain_steps_per_scene,
                             budget_scenes=args.budget_scenes, budget_steps=budget_steps,
                             finetune_overrides=ExperimentOptions().finetune_overrides + tuple(args.overrides),
                             shards=args.shards, train_split=args.train_split, eval_split=args.eval_split,
                             arm_specs=tuple(specs), pretrain_shards=tuple(args.pretrain_shards),
                             pretrain_recipe=args.pretrain_recipe, pretrain_preset=args.pretrain_preset,
                             threads=args.threads)


def plan_or_one(opt, args, stage) -> None:
    """--plan FILE (prepare, then one command line per missing fine-tune) or --only TAG (one fine-tune)."""
    from visionpad.cli import INVOCATION
    from visionpad.train.data_efficiency.grid import run_job, write_plan
    from visionpad.train.data_efficiency.runner import prepare

    prepared = prepare(opt, stage)
    if args.plan:
        argv = ["visionpad", "data-efficiency", *_without_plan(INVOCATION["argv"])]
        n = write_plan(prepared["jobs"], argv, args.plan)
        print(f"plan: {n} of {len(prepared['jobs'])} fine-tunes to run, one command line each, in {args.plan}; "
              "then the same command with --gather")
        return
    job = [j for j in prepared["jobs"] if j["folder"].endswith("/" + args.only)]
    if not job:
        raise UsageError(f"--only {args.only!r}: not a run of this grid (its runs: "
                         f"{', '.join(j['folder'].rsplit('/', 1)[1] for j in prepared['jobs'][:4])} ...)")
    run_job(job[0], stage)
    print(f"done: {args.only}")


def run(args) -> int:
    import sys

    from tqdm import tqdm

    from visionpad.config import ConfigError
    from visionpad.shards.errors import ShardError
    from visionpad.train.data_efficiency import run_experiment, table, verdicts
    from visionpad.train.data_efficiency.runner import gather_finished
    from visionpad.train.encoder_init import InitError
    from visionpad.train.tasks import get_task

    try:
        opt = options_from(args)
        if args.plan or args.only:
            plan_or_one(opt, args, tqdm.write)
            return 0
        if args.gather:
            res = gather_finished(opt, tqdm.write)
        else:
            res = run_experiment(opt, stage=tqdm.write, executor=args.executor, ray_address=args.ray_address,
                                 ray_cpus=args.ray_cpus, ray_gpus=args.ray_gpus)
    except (ConfigError, ValueError, ShardError, InitError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("\n".join(table(res) + [""] + [v for m in get_task(opt.task).headline for v in verdicts(res, metric=m)]))
    print(f"report: {opt.out}/report{'_converge' if opt.schedule == 'converge' else ''}.md")
    return 0


def _without_plan(argv: list[str]) -> list[str]:
    """The command line without ``--plan FILE`` (or ``--plan=FILE``): what each of the plan's lines repeats."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--plan":
            skip = True
        elif not a.startswith("--plan="):
            out.append(a)
    return out
