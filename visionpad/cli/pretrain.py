"""Self-supervised VisionPAD pre-training on a shard folder.

  visionpad pretrain --shards S --preset cpu-tiny --subset 0.25 --out runs/NAME [key=value ...]
  torchrun --nproc_per_node 2 -m visionpad.cli.main pretrain ...   (gloo on CPU, nccl on GPU)

Writes OUT/config.json (resolved), OUT/scenes.json (the subset), OUT/metrics.jsonl,
OUT/previews/*.png and OUT/checkpoints/{last,best}.pt. --resume continues exactly. A flag and a key=value
override of the same key (--subset and subset=, --max-steps and max_steps=) must agree.
"""

from __future__ import annotations

import sys


def add_arguments(p):
    from visionpad.cli.training import add_run_arguments

    add_run_arguments(p)
    p.add_argument("--loss-preset", default=None, help="paper (0.5, 1, 1) | released-code (0.15, 0.1, 10)")
    p.add_argument("--subset", type=float, default=None, help="fraction of scenes (0, 1] (nested, fixed by subset_seed)")


def run(args) -> int:
    from visionpad.cli.training import resume_mode, run_config, train_with_bar
    from visionpad.config import ConfigError
    from visionpad.train.pretrain import run_pretrain
    from visionpad.train.tasks.pretrain.task import PretrainTask

    try:
        resume = resume_mode(args)
        cfg = run_config(args, {"subset": args.subset}, args.loss_preset)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return train_with_bar("pretrain", PretrainTask.progress_keys,
                          lambda on_step: run_pretrain(cfg, args.shards, args.out, resume=resume,
                                                     overwrite=args.overwrite, on_step=on_step))
