"""What a pre-training checkpoint makes of each shown key frame, as Rerun entities in the global frame:

* ``world/model/<CH>``: the render camera (the model's reference frame placed by the key frame's pose, the
  render-size pinhole) with ``rgb`` (the rendered image) and ``depth`` (expected depth in metres where the render
  covers the pixel, so the viewer lifts it into 3D);
* ``world/model/gaussians``: the Gaussians that are rendered (opacity > 0) as points coloured by their colour,
  with their opacity as alpha and their mean scale as radius;
* ``world/model/velocity``: the velocity head's per-voxel velocity as arrows where the speed is at least
  ``MIN_SPEED_MPS``.
"""

from __future__ import annotations

import numpy as np
import torch

from visionpad.geometry.voxels import voxel_centres
from visionpad.model.gaussian_decoder import eval_sh
from visionpad.render import covered_depth

from ...datasets import StreamingLoader
from .. import build
from ..tasks.pretrain.evaluation import MIN_COVERAGE_ALPHA, load_model
from . import scene as sc

MIN_SPEED_MPS = 0.5   # below this a voxel's velocity is not drawn: a walking pedestrian moves ~1.4 m/s, and the
                      # head's output over static voxels is small but never exactly 0
ARROW_SECONDS = 0.5   # an arrow is where the voxel's content goes in half a second


def gaussian_points(gs: dict, b: int, keep: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(means [N, 3], RGBA uint8 [N, 4], radii [N]) of batch element b's rendered Gaussians (``keep`` [N] bool,
    ``VisionPAD.rendered``)."""
    o = gs["opacities"][b]
    if gs["colors"] is not None:
        col = gs["colors"][b][keep]
    else:  # view-dependent colour: its direction-free part (degree 0)
        sh = gs["sh"][b][keep]
        col = eval_sh(0, sh, torch.zeros(*sh.shape[:-2], 3)).clamp(0, 1)
    rgba = torch.cat([col, o[keep, None].clamp(0, 1)], -1)
    return (gs["means"][b][keep].numpy(), (rgba * 255 + 0.5).to(torch.uint8).numpy(),
            gs["scales"][b][keep].mean(-1).numpy())


def velocity_arrows(velocity: torch.Tensor, grid_min, grid_max) -> tuple[np.ndarray, np.ndarray]:
    """(origins [M, 3], vectors [M, 3]) from velocity [2, X, Y, Z] (m/s, reference frame x, y)."""
    centres = voxel_centres(grid_min, grid_max, velocity.shape[1:])        # [X, Y, Z, 3]
    v = velocity.permute(1, 2, 3, 0)                                       # [X, Y, Z, 2]
    moving = v.norm(dim=-1) >= MIN_SPEED_MPS
    vec = torch.cat([v[moving], torch.zeros(int(moving.sum()), 1)], -1) * ARROW_SECONDS
    return centres[moving].numpy(), vec.numpy()


@torch.no_grad()
def log_model(rec, checkpoint: str, shards: str, scene: sc.Scene, shown: set) -> int:
    """Run the checkpoint on the scene's shown key frames and log its outputs; returns how many were logged."""
    rr = sc._rr()
    model, cfg = load_model(checkpoint)
    ds = build.dataset(cfg, shards, "evaluate", scenes=[scene.name])
    index = scene.keyframe_index()
    spec, n = model.spec, 0
    for batch in StreamingLoader(ds):
        tok = batch["sample_token"][0]
        if tok not in shown:
            continue
        o = model(batch, with_adjacent=False)
        i, t = index[tok]
        sc.set_time(rec, t, i)
        T_global_ref = batch["T_global_ego"][0, 0].double().numpy()
        for v, ch in enumerate(ds.channels):
            e = f"world/model/{sc.entity_part(ch)}"
            W, H = o["color"].shape[-1], o["color"].shape[-2]
            rec.log(e, sc.transform(T_global_ref @ o["T_ref_cam"][0, v].double().numpy()))
            rec.log(e, rr.Pinhole(image_from_camera=o["K_render"][0, v].numpy(), resolution=[W, H],
                                  camera_xyz=rr.ViewCoordinates.RDF))
            rgb = (o["color"][0, v].permute(1, 2, 0).clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()
            rec.log(f"{e}/rgb", rr.Image(rgb))
            d = covered_depth(o["expected_depth"][0, v, 0], o["alpha"][0, v, 0], MIN_COVERAGE_ALPHA)
            rec.log(f"{e}/depth", rr.DepthImage(d.numpy().astype(np.float32), meter=1.0))
        means, rgba, radii = gaussian_points(o["gaussians"], 0, model.rendered(o["gaussians"], 0))
        rec.log("world/model/gaussians", sc.transform(T_global_ref))
        rec.log("world/model/gaussians", rr.Points3D(means, colors=rgba, radii=radii))
        if model.velocity_head is not None:
            origins, vectors = velocity_arrows(model.velocity_head(o["volume"])[0], spec.grid_min, spec.grid_max)
            rec.log("world/model/velocity", sc.transform(T_global_ref))
            rec.log("world/model/velocity", rr.Arrows3D(origins=origins, vectors=vectors))
        n += 1
    return n
