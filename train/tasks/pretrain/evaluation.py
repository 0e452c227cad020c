"""``visionpad evaluate``: rendered depth against LIDAR_TOP (and the synthetic world's exact depth),
rendered-image PSNR/L1, and voxel velocity end-point error against annotated boxes."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from visionpad.geometry.lidar import T_cam_lidar, lidar_depth_map
from visionpad.io_utils import atomic_write_json
from visionpad.geometry.voxels import voxel_centres
from visionpad.render import covered_depth
from visionpad.safe_paths import redact
from visionpad.shards.errors import ShardError
from visionpad.synth import gt as synth_gt

from ....datasets import Boxes, LidarPoints, StreamingLoader
from ... import build
from ...encoder_init import load_trained
from visionpad.depth_metrics import DepthAccumulator, points_in_box, psnr
from ...run_folder import trained_scenes_scored
from ...tensorboard_log import log_evaluation

logger = logging.getLogger(__name__)
MIN_EVAL_DEPTH_M = 0.5
MOVING_MPS = 0.5  # boxes faster than this are dynamic for the velocity metric
MIN_COVERAGE_ALPHA = 1e-3  # a pixel with less rendered alpha has no depth (0, which the metrics cap at their minimum)
EVAL_FIELDS = (LidarPoints(), Boxes())  # depth against LiDAR, velocity against the annotated boxes


def default_max_depth(cfg) -> float:
    """Deepest GT depth that counts: 1.5x the grid's largest half extent (no Gaussian exists beyond
    the grid), at most the usual 80 m."""
    half = max(max(abs(a), abs(b)) for a, b in zip(cfg.grid_min[:2], cfg.grid_max[:2]))
    return float(min(80.0, 1.5 * half))


def load_model(checkpoint, device="cpu"):
    """(VisionPAD in eval mode, config) of a pre-training checkpoint."""
    return load_trained(checkpoint, "pretrain", device)


def rendered_depth(out: dict) -> np.ndarray:
    """Expected depth [V, H, W] of batch element 0, 0 where the render has no coverage."""
    return covered_depth(out["expected_depth"][0, :, 0], out["alpha"][0, :, 0], MIN_COVERAGE_ALPHA).numpy()


def moves_across_heading(gv: np.ndarray) -> bool:
    """Velocity [2] in the reference ego frame (x = heading) more than 45 deg off the heading: the kind
    of motion a monocular temporal loss can see (motion along it is explained exactly by a wrongly
    scaled static depth, see synth.world)."""
    return bool(abs(gv[1]) > abs(gv[0]))


def box_voxel_velocities(batch: dict, centres: np.ndarray, grow: float = 1.0):
    """(voxels inside the box [N] bool, annotated velocity [2] m/s) per box of batch element 0 with a
    finite velocity and at least one voxel centre inside; boxes come in the reference ego frame
    (CAM_FRONT's ego pose), the frame the velocity head predicts in. ``grow`` scales the boxes."""
    bx = batch["boxes"][0]
    for i in range(len(bx["category"])):
        gv = np.asarray(bx["velocity"][i], np.float64)[:2]
        if not np.all(np.isfinite(gv)):
            continue
        inside = points_in_box(centres, np.asarray(bx["center"][i], np.float64), np.asarray(bx["size_wlh"][i]) * grow,
                               float(bx["yaw"][i]))
        if inside.any():
            yield inside, gv


def _exact_depth_root(ds, dataroot: str | None) -> str | None:
    """The dataroot whose ``visionpad_gt`` may hold a synthetic world's exact depth: the one the evaluated scenes come
    from; None when it is not known here, or when they come from several (depth is then scored against LiDAR)."""
    try:
        return ds.src.index.source_of(ds.scene_names, "depth evaluation").local_dataroot(dataroot)
    except ShardError:
        logger.info("the evaluated scenes come from several dataroots: depth is scored against LiDAR, not against "
                    "a synthetic world's exact depth")
        return None


@torch.no_grad()
def evaluate(checkpoint, shards: str, split: str | None = None, max_samples: int | None = None,
             max_depth: float | None = None, dataroot: str | None = None, progress=None) -> dict:
    """Depth, image and velocity metrics of a pre-training checkpoint on ``split``; ``progress()`` per sample."""
    model, cfg = load_model(checkpoint)
    max_depth = max_depth or default_max_depth(cfg)
    ds = build.dataset(cfg, shards, "evaluate", fields=EVAL_FIELDS, split=split)
    leaked = trained_scenes_scored(checkpoint, ds.scene_names)
    root = _exact_depth_root(ds, dataroot)
    gt_dir = synth_gt.images_dir(root) if root else None
    has_gt = gt_dir is not None and gt_dir.is_dir()
    lid, exact = DepthAccumulator(MIN_EVAL_DEPTH_M, max_depth), DepthAccumulator(MIN_EVAL_DEPTH_M, max_depth)
    # the synthetic world's per-pixel velocity splits exact-GT pixels into static and moving ones
    exact_static, exact_moving = DepthAccumulator(MIN_EVAL_DEPTH_M, max_depth), DepthAccumulator(MIN_EVAL_DEPTH_M, max_depth)
    psnrs, l1s, epe_dyn, epe_static, zero_dyn = [], [], [], [], []
    epe_across, zero_across = [], []  # boxes for which moves_across_heading
    W, H = cfg.render_size
    centres = voxel_centres(cfg.grid_min, cfg.grid_max, cfg.grid_dims).reshape(-1, 3).numpy()
    n = 0
    for batch in StreamingLoader(ds):
        out = model(batch, with_adjacent=False)
        pred = rendered_depth(out)
        K = out["K_render"][0].numpy().astype(np.float64)
        Tg = batch["T_global_ego"][0].numpy()
        Tec = batch["T_ego_cam"][0].numpy().astype(np.float64)
        pts = batch["lidar_points"][0].numpy()
        Tgl, Tel = batch["T_global_ego_lidar"][0].numpy(), batch["T_ego_lidar"][0].numpy().astype(np.float64)
        for v in range(pred.shape[0]):
            lid.add(pred[v], lidar_depth_map(pts, T_cam_lidar(Tg[v], Tec[v], Tgl, Tel), K[v], W, H))
            if has_gt:
                f = gt_dir / f"{batch['token'][0][v]}.npz"
                if f.exists():
                    gd, speed = synth_gt.exact_depth_and_speed(f, W, H)
                    exact.add(pred[v], gd)
                    moving = speed >= MOVING_MPS
                    exact_static.add(pred[v], np.where(moving, 0.0, gd))
                    exact_moving.add(pred[v], np.where(moving, gd, 0.0))
            c = out["color"][0, v].numpy()
            t = out["target"][0, v].numpy()
            psnrs.append(psnr(c, t))
            l1s.append(float(np.abs(c - t).mean()))
        if model.velocity_head is not None:
            vel = model.velocity_head(out["volume"])[0].reshape(2, -1).T.numpy()       # [N,2] reference ego frame
            for inside, gv in box_voxel_velocities(batch, centres):
                err = np.linalg.norm(vel[inside] - gv, axis=1)
                speed = float(np.linalg.norm(gv))
                if speed >= MOVING_MPS:
                    epe_dyn.extend(err.tolist())
                    zero_dyn.extend([speed] * len(err))
                    if moves_across_heading(gv):
                        epe_across.extend(err.tolist())
                        zero_across.extend([speed] * len(err))
                else:
                    epe_static.extend(err.tolist())
        n += 1
        if progress:
            progress()
        if max_samples and n >= max_samples:
            break
    res = {"checkpoint": str(checkpoint), "shards": redact(shards), "split": split, "samples": n, "trained_scenes_scored": leaked,
           "depth_lidar": lid.result(), "image": {"psnr": float(np.mean(psnrs)) if psnrs else None,
                                                   "l1": float(np.mean(l1s)) if l1s else None}}
    if has_gt:
        res["depth_exact"] = exact.result()
        res["depth_exact_static"] = exact_static.result()
        res["depth_exact_moving"] = exact_moving.result()
    if model.velocity_head is not None:
        res["velocity"] = {"epe_dynamic": float(np.mean(epe_dyn)) if epe_dyn else None,
                           "epe_static": float(np.mean(epe_static)) if epe_static else None,
                           "epe_dynamic_zero_baseline": float(np.mean(zero_dyn)) if zero_dyn else None,
                           "dynamic_voxels": len(epe_dyn), "static_voxels": len(epe_static),
                           "epe_across": float(np.mean(epe_across)) if epe_across else None,
                           "epe_across_zero_baseline": float(np.mean(zero_across)) if zero_across else None,
                           "across_voxels": len(epe_across)}
    run = Path(checkpoint).resolve().parent.parent
    if (run / "config.json").exists():  # a run's own checkpoint: the run keeps its last depth evaluation
        atomic_write_json(run / f"eval_depth_{split or 'all'}.json", res)
        log_evaluation(checkpoint, {k: res[k] for k in res if k.startswith(("depth", "image", "velocity"))},
                       f"eval/depth/{split or 'all'}/")
    return res


def format_table(res: dict) -> str:
    lines = [f"samples {res['samples']}  split {res['split']}"]
    if not res.get("depth_lidar", {}).get("metric"):
        lines.append("depth_lidar: no LiDAR points in these key frames (a dataset without a lidar sensor, or prep "
                     "--lidar chose none): rendered depth is not scored against LiDAR")
    for key in ("depth_lidar", "depth_exact", "depth_exact_static", "depth_exact_moving"):
        if key in res and res[key].get("metric"):
            r = res[key]
            lines.append(f"{key} ({r['images']} images, {r['pixels']} px, {r['range_m'][0]}-{r['range_m'][1]} m)")
            lines.append("  " + " ".join(f"{k:>9}" for k in ("", "abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")))
            for mode in ("metric", "median_scaled"):
                lines.append("  " + f"{mode[:9]:>9} " + " ".join(f"{r[mode][k]:9.4f}" for k in
                                                                 ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")))
    if res["image"]["psnr"] is not None:
        lines.append(f"image  psnr {res['image']['psnr']:.2f} dB  l1 {res['image']['l1']:.4f}")
    if "velocity" in res:
        v = res["velocity"]
        fmt = lambda x: "n/a" if x is None else f"{x:.3f}"
        lines.append(f"velocity EPE dynamic {fmt(v['epe_dynamic'])} m/s (zero-velocity baseline "
                     f"{fmt(v['epe_dynamic_zero_baseline'])}, {v['dynamic_voxels']} voxels)  static {fmt(v['epe_static'])} m/s "
                     f"({v['static_voxels']} voxels)")
        if v.get("across_voxels"):
            lines.append(f"  of which moving across the ego's heading: EPE {fmt(v['epe_across'])} m/s (zero-velocity "
                         f"baseline {fmt(v['epe_across_zero_baseline'])}, {v['across_voxels']} voxels)")
    return "\n".join(lines)
