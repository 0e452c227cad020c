"""Render every camera image of the chosen samples with a checkpoint: OUT/<channel>/<sample_data token>.png
(RGB at the render size) and OUT/<channel>/<token>.npy (expected depth in metres, 0 where nothing was
rendered), listed in OUT/index.csv (token, channel, timestamp_us, scene_name, sample_token, png, npy)."""

from __future__ import annotations

from tqdm import tqdm


def add_arguments(p):
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--shards", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--split", default=None)
    p.add_argument("--max-samples", type=int, default=None)


def run(args) -> int:
    from visionpad.train.render_export import render_export

    with tqdm(desc="render", unit="sample") as bar:
        n = render_export(args.checkpoint, args.shards, args.out, args.split, args.max_samples, progress=lambda: bar.update(1))
    print(f"wrote {n} renders (png + npy) to {args.out}")
    return 0
