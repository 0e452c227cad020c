"""Fine-tune the pre-trained encoder on a downstream task with a fixed fraction of the labels.

  visionpad finetune --task detection --shards S --init runs/pt/checkpoints/last.pt --labels 0.1 --out runs/det10
  visionpad finetune --task detection --shards S --init scratch --labels 0.1 --out runs/det10-scratch
  visionpad finetune --task occupancy --shards S --init runs/pt/checkpoints/last.pt --labels 0.1 --out runs/occ10

--init loads every encoder tensor (backbone, neck, view transform) of a pre-training checkpoint and
refuses one whose encoder differs; 'scratch' starts from the same seeded initialisation. --labels F
keeps the nested, seeded fraction F of the training split's scenes (OUT/scenes.json lists them).
The preset and key=value overrides must give the encoder of the --init checkpoint. Writes
OUT/config.json, OUT/scenes.json, OUT/metrics.jsonl, OUT/previews/*.png (detection: BEV boxes and
heatmap; occupancy: BEV of prediction and ground truth) and OUT/checkpoints/{last,best}.pt; --resume
continues exactly. torchrun works as for pretrain. Occupancy needs shards prepared with --occ-root.
"""

from __future__ import annotations

import sys


def add_arguments(p):
    from visionpad.cli.training import add_run_arguments

    add_run_arguments(p, preset_help="cpu-tiny | light | paper (must match the --init encoder)")
    p.add_argument("--task", default="detection", choices=["detection", "occupancy"])
    p.add_argument("--init", required=True, help="pre-training checkpoint, or 'scratch'")
    p.add_argument("--labels", type=float, default=1.0, help="fraction of the labelled training scenes (0, 1]")


def run(args) -> int:
    from visionpad.cli.training import train_with_bar
    from visionpad.config import ConfigError, make_config
    from visionpad.train.finetune import run_finetune

    try:
        ov = [f"task={args.task}", f"init={args.init}", f"labels={args.labels}", *args.overrides]
        if args.max_steps is not None:
            ov.append(f"max_steps={args.max_steps}")
        cfg = make_config(args.preset, ov)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    keys = ("total", "heatmap", "reg") if args.task == "detection" else ("total", "ce", "lovasz")
    return train_with_bar(f"finetune {args.task}", keys,
                          lambda on_step: run_finetune(cfg, args.shards, args.out, resume=args.resume,
                                                     overwrite=args.overwrite, on_step=on_step),
                          threads=args.threads)
