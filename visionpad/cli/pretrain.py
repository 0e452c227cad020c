"""Self-supervised VisionPAD pre-training on a shard folder.

  visionpad pretrain --shards S --preset cpu-tiny --subset 0.25 --out runs/NAME [key=value ...]
  torchrun --nproc_per_node 2 -m visionpad.cli.main pretrain ...   (gloo on CPU, nccl on GPU)

--recipe measured (the default) is the recipe every pre-training figure of benchmarks/results was made with: the
released code's loss weights, no backbone-input masking; --recipe paper is the paper's text (its weights, 30 %
masking). --loss-preset and key=value overrides change either. Writes OUT/config.json (resolved), OUT/scenes.json
(the subset), OUT/metrics.jsonl, OUT/previews/*.png and OUT/checkpoints/{last,best}.pt. --resume continues exactly
(a run started before --recipe existed, under the paper's weights, resumes under them). A flag and a key=value
override of the same key (--subset and subset=, --max-steps and max_steps=) must agree.
"""

from __future__ import annotations

import sys


def add_arguments(p):
    from visionpad.cli.training import add_run_arguments

    add_run_arguments(p)
    p.add_argument("--recipe", default=None, help="measured (default: the released code's loss weights, no masking; "
                   "every figure of the results pages) | paper (the paper's weights, 30 %% masking)")
    p.add_argument("--loss-preset", default=None, help="paper (0.5, 1, 1) | released-code (0.15, 0.1, 10); "
                   "replaces the recipe's")
    p.add_argument("--subset", type=float, default=None, help="fraction of scenes (0, 1] (nested, fixed by subset_seed)")


def run(args) -> int:
    from visionpad.cli.training import resume_mode, run_config, train_with_bar
    from visionpad.config import ConfigError, recipe
    from visionpad.train.pretrain import run_pretrain
    from visionpad.train.tasks.pretrain.task import PretrainTask

    try:
        resume = resume_mode(args)
        loss_preset, recipe_keys = recipe(args.recipe or resumed_recipe(args.out, resume))
        args.overrides = [*recipe_keys, *args.overrides]  # the user's overrides after the recipe's: theirs win
        cfg = run_config(args, {"subset": args.subset}, args.loss_preset or loss_preset)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return train_with_bar("pretrain", PretrainTask.progress_keys,
                          lambda on_step: run_pretrain(cfg, args.shards, args.out, resume=resume,
                                                     overwrite=args.overwrite, on_step=on_step))


def resumed_recipe(out: str, resume) -> str:
    """The default recipe, except for a resumed run started under the earlier default (the paper's loss weights and
    masking, before --recipe existed), which resumes under the recipe it started with (with a one-line notice)."""
    import json
    import logging
    from pathlib import Path

    from visionpad.config import DEFAULT_RECIPE, LOSS_PRESETS, RECIPES

    saved = Path(out) / "config.json"
    if not resume or not saved.is_file():
        return DEFAULT_RECIPE
    try:
        c = json.loads(saved.read_text())
    except (OSError, ValueError):
        return DEFAULT_RECIPE
    paper = LOSS_PRESETS[RECIPES["paper"][0]]
    if isinstance(c, dict) and all(c.get(k) == v for k, v in paper.items()) and c.get("mask_ratio") == 0.3:
        logging.getLogger(__name__).warning("%s was started under the earlier default recipe (the paper's weights, "
                                            "masking 0.3): resuming it with --recipe paper", out)
        return "paper"
    return DEFAULT_RECIPE
