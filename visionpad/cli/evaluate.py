"""Evaluate a checkpoint.

--task pretrain (or its earlier name depth; pre-training checkpoints): rendered depth vs the key frame's LiDAR points
projected into every key-frame camera (and vs the exact depth of the synthetic world when present),
AbsRel/SqRel/RMSE/RMSE-log/delta,
metric and median-scaled; PSNR/L1 of the renders; velocity end-point error on voxels inside
moving boxes and inside static boxes. Writes JSON and prints a table.

--task detection (fine-tune checkpoints): predictions on every key frame of --split (default the
version's val split) -> OUT/results_nusc.json (the official submission format, global frame) ->
nuscenes-devkit DetectionEval (detection_cvpr_2019) against the dataroot named in the shard index:
NDS, mAP, the five TP errors and per-class AP, also with class ranges clipped to the model's grid;
BEV and camera pictures in OUT/pictures. OUT defaults to RUN/eval_detection_<split>.

--task occupancy (occupancy fine-tunes; shards prepared with --occ-root): every labelled key frame of --split
-> the Occ3D protocol: confusion matrix over mask_camera voxels, IoU per class, mIoU over the 17 non-free
classes (classes absent from the ground truth are listed, not averaged), geometry IoU; over the whole
Occ3D grid and inside the model's grid; BEV and camera pictures in OUT/pictures (Occ3D colours).
OUT defaults to RUN/eval_occupancy_<split>.

--task map (map fine-tunes; shards of a dataroot with maps/expansion/<location>.json): every mapped key frame of
--split on the run's canvas -> the BEVFusion protocol (IoU per class at thresholds 0.35-0.65 and the best of them,
mean over the classes) and the UniAD protocol (lanes IoU = the union of divider, ped-crossing and contour masks at
0.5; drivable IoU), over the whole canvas and inside the model's grid (classes absent from the ground truth are
listed, not averaged); BEV and camera pictures in OUT/pictures. OUT defaults to RUN/eval_map_<split>.
"""

from __future__ import annotations


from tqdm import tqdm

from visionpad.io_utils import atomic_write_json


def add_arguments(p):
    from visionpad.train.tasks import finetune_task_names

    p.add_argument("--task", default="pretrain", choices=["pretrain", "depth", *finetune_task_names()],
                   help="pretrain: a pre-training checkpoint (its rendered depth, images and velocity; 'depth' is "
                        "the same, its earlier name); a downstream task: its fine-tune")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--shards", required=True)
    p.add_argument("--split", default=None, help="devkit split of the evaluation scenes (e.g. mini_val)")
    p.add_argument("--max-samples", type=int, default=None)
    p.add_argument("--max-depth", type=float, default=None, help="depth: depth cap (default from the grid)")
    p.add_argument("--json", default=None, help="write the metrics here")
    p.add_argument("--out", default=None, help="a downstream task: folder for the results and pictures")
    p.add_argument("--pictures", type=int, default=4, help="a downstream task: samples to draw")
    p.add_argument("--dataroot", default=None,
                   help="this machine's copy of the dataroot the shards were made from (default: the path index.json "
                        "records): detection's devkit tables, depth's exact ground truth of a synthetic world")
    from visionpad.cli.training import add_threads_argument

    add_threads_argument(p)


def _task(args):
    """(evaluate(progress) -> result, format, the errors shown as one line) of ``--task``."""
    from visionpad.shards.errors import ShardError

    if args.task in ("pretrain", "depth"):
        from visionpad.train.tasks.pretrain.evaluation import evaluate, format_table

        # ResumeError (an unreadable, corrupt or non-finite checkpoint) is a ValueError
        return (lambda progress: evaluate(args.checkpoint, args.shards, args.split, args.max_samples, args.max_depth,
                                          dataroot=args.dataroot, progress=progress), format_table, (ShardError, ValueError))
    from visionpad.train.tasks import get_task

    task = get_task(args.task)
    return (lambda progress: task.evaluate(args.checkpoint, args.shards, args.split, args.out, args.max_samples,
                                           args.pictures, progress=progress, dataroot=args.dataroot),
            task.format_result, (*task.evaluation_errors(), ShardError, ValueError))


def run(args) -> int:
    import sys

    from visionpad.cli.training import apply_threads

    apply_threads(args.threads)
    evaluate, fmt, errors = _task(args)
    try:
        with tqdm(desc=f"evaluate {args.task}", unit="sample") as bar:
            res = evaluate(bar.update)
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(fmt(res))
    if args.json:
        atomic_write_json(args.json, res)
    return 0
