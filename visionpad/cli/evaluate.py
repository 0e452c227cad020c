"""Evaluate a checkpoint: rendered depth vs LIDAR_TOP points projected into every key-frame camera
(and vs the exact depth of the synthetic world when present), AbsRel/SqRel/RMSE/RMSE-log/delta,
metric and median-scaled; PSNR/L1 of the renders; velocity end-point error on voxels inside
moving boxes and inside static boxes. Writes JSON and prints a table.
"""

from __future__ import annotations


from visionpad.io_utils import atomic_write_json

HELP = "depth / image / velocity metrics of a checkpoint"


def add_arguments(p):
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--shards", required=True)
    p.add_argument("--split", default=None, help="devkit split of the evaluation scenes (e.g. mini_val)")
    p.add_argument("--max-samples", type=int, default=None)
    p.add_argument("--max-depth", type=float, default=None, help="depth cap (default from the grid)")
    p.add_argument("--json", default=None, help="write the metrics here")


def run(args) -> int:
    from visionpad.train.evaluate import evaluate, format_table

    res = evaluate(args.checkpoint, args.shards, args.split, args.max_samples, args.max_depth)
    print(format_table(res))
    if args.json:
        atomic_write_json(args.json, res)
    return 0
