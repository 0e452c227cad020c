"""Can the velocity loss see the true motion? L_vel with the annotated velocity field put in place
of the velocity head's output, against zero and negated fields, per warp offset.

  python -m benchmarks.studies.velocity_signal --checkpoint C --shards S [--offsets 1,2,3 --samples 25]

If L_vel(annotated) is not below L_vel(zero), gradient descent on L_vel cannot find the motion:
the renders of the (frozen) model are too coarse for the displacement v * dt to change them.
Samples without a moving box are skipped. Boxes are grown by 30 % so the field covers the
Gaussians of the object's surface voxels. ``--motion across`` keeps only boxes moving more than
45 deg off the ego's heading (the synthetic world's crossing traffic, ``synth --cross-traffic``):
motion along the heading is explained by a wrongly scaled static depth, so no field can help there.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch

from benchmarks.common import machine

from visionpad.datasets import AdjacentFrameDataset, Boxes, LidarPoints, StreamingLoader
from visionpad.geometry.voxels import voxel_centres
from visionpad.losses.pretrain import pretrain_losses
from visionpad.train import build
from visionpad.train.tasks.pretrain.evaluation import MOVING_MPS, box_voxel_velocities, load_model, moves_across_heading

BOX_GROW = 1.3


def annotated_field(batch, centres, dims, across_only=False):
    field = np.zeros((len(centres), 2), np.float32)
    moving = False
    for inside, gv in box_voxel_velocities(batch, centres, BOX_GROW):
        if across_only and not moves_across_heading(gv):
            continue
        field[inside] = gv
        moving |= bool(np.linalg.norm(gv) >= MOVING_MPS)
    return torch.from_numpy(field.T.reshape(1, 2, *dims).copy()), moving


@torch.no_grad()
def measure(checkpoint, shards, offset, samples, split, across_only=False):
    model, cfg = load_model(checkpoint)
    cfg = dataclasses.replace(cfg, warp_offset=offset, use_photometric=False, w_smooth=0.0)
    model.warp_spec = dataclasses.replace(model.warp_spec, offset=offset)
    spec = build.loss_spec(cfg)
    ds = AdjacentFrameDataset(shards, shuffle=False, offsets=(offset,), fields=(Boxes(), LidarPoints()),
                              split=split, verify="size")
    centres = voxel_centres(cfg.grid_min, cfg.grid_max, cfg.grid_dims).reshape(-1, 3).numpy()
    fields = {"zero": 0.0, "annotated": 1.0, "negated": -1.0, "2x annotated": 2.0}
    res = {k: [] for k in fields}
    head = model.velocity_head.forward
    try:
        for batch in StreamingLoader(ds):
            gt, moving = annotated_field(batch, centres, cfg.grid_dims, across_only)
            if not moving:
                continue
            for k, scale in fields.items():
                model.velocity_head.forward = lambda vol, f=gt * scale: f
                res[k].append(float(pretrain_losses(spec, batch, model(batch))["vel"]))
            if len(res["zero"]) >= samples:
                break
    finally:
        model.velocity_head.forward = head
    return {k: np.array(v) for k, v in res.items()}, cfg


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--shards", required=True)
    ap.add_argument("--offsets", default="1,2,3")
    ap.add_argument("--samples", type=int, default=25)
    ap.add_argument("--split", default="mini_train")
    ap.add_argument("--motion", choices=("all", "across"), default="all")
    a = ap.parse_args()
    print(f"machine: {machine()}\ncheckpoint: {a.checkpoint}, {a.samples} samples with a moving box ({a.split}), "
          f"motion: {a.motion}\n")
    print("| warp offset | dt (12 Hz) | L_vel zero | annotated - zero | negated - zero | 2x annotated - zero "
          "| samples where annotated < zero |")
    print("|---|---|---|---|---|---|---|")
    for off in (int(x) for x in a.offsets.split(",")):
        r, _ = measure(a.checkpoint, a.shards, off, a.samples, a.split, a.motion == "across")
        z = r["zero"]
        d = {k: float(np.mean(v - z)) for k, v in r.items()}
        print(f"| {off:+d} | {off / 12:.3f} s | {z.mean():.5f} | {d['annotated']:+.2e} | {d['negated']:+.2e} | "
              f"{d['2x annotated']:+.2e} | {np.mean(r['annotated'] < z):.0%} ({len(z)}) |")


if __name__ == "__main__":
    main()
