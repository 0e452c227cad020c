"""Fine-tune the pre-trained encoder on a downstream task with a fixed fraction of the labels.

  visionpad finetune --task detection --shards S --init runs/pt/checkpoints/last.pt --labels 0.1 --out runs/det10
  visionpad finetune --task detection --shards S --init scratch --labels 0.1 --out runs/det10-scratch
  visionpad finetune --task occupancy --shards S --init runs/pt/checkpoints/last.pt --labels 0.1 --out runs/occ10
  visionpad finetune --task map --shards S --init runs/pt/checkpoints/last.pt --labels 0.1 --out runs/map10

--init loads every encoder tensor (backbone, neck, view transform) of a pre-training checkpoint and
refuses one whose encoder differs; without --preset the preset and encoder settings are the checkpoint's (key=value
overrides still win); 'scratch' starts from the same seeded initialisation. --labels F
keeps the nested, seeded fraction F of the training split's scenes (config key subset; OUT/scenes.json lists
them). The preset and key=value overrides must give the encoder of the --init checkpoint; a flag and an
override of the same key must agree. Writes OUT/config.json, OUT/scenes.json, OUT/metrics.jsonl,
OUT/previews/*.png (detection: BEV boxes and heatmap; occupancy: BEV of prediction and ground truth) and
OUT/checkpoints/{last,best}.pt; --resume continues exactly. torchrun works as for pretrain. Occupancy needs
shards prepared with --occ-root; map needs shards of a dataroot with the map expansion (maps/expansion/*.json), its
canvas is config key map_canvas (bevfusion | uniad | HALF:CELL).
"""

from __future__ import annotations

import sys

def add_arguments(p):
    from visionpad.cli.training import add_run_arguments

    add_run_arguments(p, preset_help="cpu-tiny | light | paper (default: the --init checkpoint's, with its encoder "
                                     "settings; else cpu-tiny)", preset_default=None)
    from visionpad.train.tasks import finetune_task_names

    p.add_argument("--task", default=None, choices=finetune_task_names(), help="(default: detection)")
    p.add_argument("--init", required=True, help="pre-training checkpoint, or 'scratch'")
    p.add_argument("--labels", type=float, default=None,
                   help="fraction of the labelled training scenes (0, 1] (config key subset; default 1)")
    p.add_argument("--class-map", default=None,
                   help="detection: JSON {category: detection class or null} for tables with other category names "
                        "(config key class_map; example docs/examples/lyft_class_map.json)")


def run(args) -> int:
    from visionpad.cli.training import resume_mode, run_config, train_with_bar
    from visionpad.config import ConfigError, override_keys
    from visionpad.train.encoder_init import InitError
    from visionpad.train.finetune import run_finetune
    from visionpad.train.tasks import get_task

    task = args.task or (None if "task" in override_keys(args.overrides) else "detection")
    try:
        resume = resume_mode(args)
        encoder_from_init(args)
        cfg = run_config(args, {"task": task, "init": args.init, "subset": args.labels, "class_map": args.class_map},
                         flag_names={"subset": "--labels", "class_map": "--class-map"})
    except (ConfigError, InitError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return train_with_bar(f"finetune {cfg.task}", get_task(cfg.task).progress_keys,
                          lambda on_step: run_finetune(cfg, args.shards, args.out, resume=resume,
                                                     overwrite=args.overwrite, on_step=on_step))


def encoder_from_init(args) -> None:
    """Without --preset: the preset and encoder settings of the --init checkpoint (before the user's overrides, which
    win); cpu-tiny for --init scratch."""
    import logging

    if args.preset is not None:
        return
    args.preset = "cpu-tiny"
    if args.init in ("", "scratch"):
        return
    from visionpad.train.encoder_init import encoder_settings

    args.preset, values = encoder_settings(args.init)
    args.overrides = [f"{k}={tuple(v) if isinstance(v, list) else v}" for k, v in values.items()] + list(args.overrides)
    logging.getLogger(__name__).info("--init %s: preset %s and its encoder settings (%s)", args.init, args.preset,
                                     ", ".join(values))
