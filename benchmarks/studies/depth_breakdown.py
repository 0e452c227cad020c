"""Where is the depth error? Pooled per-pixel AbsRel against the synthetic world's exact depth, split by
ground-truth distance and by static / moving pixels (the world's per-pixel velocity), and per camera.

  python -m benchmarks.studies.depth_breakdown --checkpoint C --shards S [--split mini_val] [--untrained]

``--untrained``: the same model at its initial weights (the checkpoint's config and seed, no step taken), the
baseline the trained figures are read against. Cameras are the shards' own (any rig).

``share`` is the bin's part of the pooled AbsRel sum: it says which pixels a better model would have
to fix. (``visionpad evaluate`` averages per image, as the Monodepth2 protocol does; the pooled figure
printed here differs from it slightly.)
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from benchmarks.common import machine

from visionpad.datasets import AdjacentFrameDataset, StreamingLoader
from visionpad.synth.gt import exact_depth_and_speed, images_dir
from visionpad.train.tasks.pretrain.evaluation import (MIN_EVAL_DEPTH_M, MOVING_MPS, default_max_depth,
                                      load_model, rendered_depth)

EDGES_M = (0.5, 4, 8, 12, 16, 20, 24, 30, 36, 48, 80)


@torch.no_grad()
def breakdown(checkpoint: str, shards: str, split: str, untrained: bool = False) -> dict:
    model, cfg = load_model(checkpoint)
    if untrained:
        from visionpad.train import build

        torch.manual_seed(cfg.seed)  # a run's initial weights are a function of its seed (train.recipe)
        model = build.pretrain_model(cfg).eval()
    max_depth = default_max_depth(cfg)
    ds = AdjacentFrameDataset(shards, shuffle=False, offsets=(), split=split, verify="size")
    gt_dir = images_dir(ds.src.index.source.local_dataroot())
    if not gt_dir.is_dir():
        raise SystemExit(f"{gt_dir} does not exist: the breakdown needs the synthetic world's exact depth")
    edges = [e for e in EDGES_M if e < max_depth] + [max_depth]
    W, H = cfg.render_size
    sums = np.zeros((2, len(edges) - 1))   # [static / moving, bin]
    counts = np.zeros_like(sums)
    cam_sum, cam_n = np.zeros(len(ds.channels)), np.zeros(len(ds.channels))
    for batch in StreamingLoader(ds):
        depth = rendered_depth(model(batch, with_adjacent=False))
        for v in range(depth.shape[0]):
            gd, speed = exact_depth_and_speed(gt_dir / f"{batch['token'][0][v]}.npz", W, H)
            ok = (gd > MIN_EVAL_DEPTH_M) & (gd < max_depth)
            pred = np.clip(depth[v], MIN_EVAL_DEPTH_M, max_depth)  # as evaluate's metrics
            err = np.abs(pred - gd) / np.where(ok, gd, 1.0)
            cam_sum[v] += err[ok].sum()
            cam_n[v] += ok.sum()
            b = np.digitize(gd, edges) - 1
            for moving in (0, 1):
                sel = ok & ((speed >= MOVING_MPS) == bool(moving))
                np.add.at(sums[moving], b[sel], err[sel])
                np.add.at(counts[moving], b[sel], 1)
    total = sums.sum()
    rows = []
    for i in range(len(edges) - 1):
        for moving, name in ((0, "static"), (1, "moving")):
            n = counts[moving, i]
            rows.append({"range_m": [edges[i], edges[i + 1]], "pixels": name, "fraction": n / counts.sum(),
                         "abs_rel": sums[moving, i] / max(n, 1), "share": sums[moving, i] / total})
    cams = {ch: cam_sum[i] / max(cam_n[i], 1) for i, ch in enumerate(ds.channels)}
    return {"pooled_abs_rel": total / counts.sum(), "rows": rows, "cameras": cams}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--shards", required=True)
    ap.add_argument("--split", default="mini_val")
    ap.add_argument("--untrained", action="store_true", help="the checkpoint's model at its initial weights")
    a = ap.parse_args()
    r = breakdown(a.checkpoint, a.shards, a.split, a.untrained)
    what = f"{a.checkpoint} untrained" if a.untrained else a.checkpoint
    print(f"# {machine()}\n# {what} on {a.split}: pooled AbsRel (exact GT) {r['pooled_abs_rel']:.4f}\n")
    print("| GT depth m | pixels | fraction of pixels | AbsRel | share of the error |\n|---|---|---|---|---|")
    for row in r["rows"]:
        lo, hi = row["range_m"]
        print(f"| {lo:g}-{hi:g} | {row['pixels']} | {row['fraction']:.3f} | {row['abs_rel']:.3f} | {row['share']:.3f} |")
    print("\n| camera | AbsRel |\n|---|---|")
    for ch, v in r["cameras"].items():
        print(f"| {ch} | {v:.3f} |")


if __name__ == "__main__":
    main()
