"""One flat, typed configuration with presets and ``key=value`` overrides (unknown keys are errors).

Presets: ``paper`` (the paper's scale; GPU), ``light`` (a single-GPU scale), ``cpu-tiny``
(trains in minutes on 2 CPU cores, on the synthetic world). Loss-weight presets: ``paper``
(0.5, 1, 1) and ``released-code`` (0.15, 0.1, 10), the weights of the public rebuttal code.

The config is read in one place, ``visionpad.train.build``, which gives every module and loss the plain
settings it uses; nothing below the training recipes holds a Config. Renamed keys keep working with a one-line
notice (``RENAMED``); a config saved before a key existed reads it as the default that reproduces the earlier
behaviour (``ADDED``), and nothing else is filled in.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import logging
from dataclasses import dataclass, fields

from visionpad.io_utils import atomic_write_json
from visionpad.render.constants import BACKENDS as RASTER_BACKENDS

logger = logging.getLogger(__name__)

@dataclass
class Config:
    preset: str = "cpu-tiny"               # the preset these values started from (cpu-tiny | light | paper)
    # image backbone (ConvNeXt, timm parameter names) and neck
    backbone_depths: tuple = (1, 1, 2, 1)  # ConvNeXt blocks per stage
    backbone_dims: tuple = (16, 32, 64, 128) # ConvNeXt channels per stage
    backbone_drop_path: float = 0.0        # stochastic depth rate of the backbone (paper: 0.2)
    feat_channels: int = 32                # channels of the neck's image features
    feat_stride: int = 8                   # image pixels per feature-map cell
    input_size: tuple = (160, 90)          # (W, H) the backbone sees; images are resized to it
    reduced_decode: bool = True            # decode JPEGs at 1/2, 1/4 or 1/8 (libjpeg DCT scaling) where the input
                                           # and render sizes need no more pixels; false = decode every pixel
    mask_ratio: float = 0.3                # backbone-input masking during pre-training (0 = off)
    mask_patch: int = 32                   # size of a masked square, input pixels
    # voxel grid and view transform (ego frame of the current CAM_FRONT image)
    grid_min: tuple = (-24.0, -24.0, -1.0)   # layer centres at z = 0, 2, 4, 6: the ground lies on a layer
    grid_max: tuple = (24.0, 24.0, 7.0)    # metres, ego frame (exclusive upper faces)
    grid_dims: tuple = (48, 48, 4)         # (X, Y, Z)
    voxel_channels: int = 32               # channels of the volume V
    vt_convs: int = 2                      # 3D convolutions after lifting image features into the volume
    input_frames: int = 1                  # frames the encoder sees: the current one plus input_frames - 1 historical
                                           # camera sweeps (the paper's CS rows: 3 = two historical frames), each
                                           # encoded in its own ego frame, warped into the current one, fused
    input_frame_stride: int = 1            # camera sweeps between input frames (1 = consecutive, ~1/12 s, as UniPAD's
                                           # and VisionPAD's cam_sweeps; 6 ~ one key-frame interval)
    # pre-training renderer
    decoder: str = "gaussian"              # gaussian (VisionPAD: Gaussians splatted) | volume (the UniPAD-style arm: an
                                           # SDF / colour field volume-rendered along sampled rays, model.volume_pad)
    vr_rays: int = 512                     # volume: pixels rendered per camera and frame in training (UniPAD: 512),
                                           # as whole 3x3 patches (vr_rays // 9 of them: the photometric SSIM window)
    vr_samples: int = 72                   # volume: uniform section points per ray (UniPAD: 72)
    vr_importance: int = 24                # volume: importance samples per ray from the coarse weights (UniPAD: 24)
    vr_channels: int = 32                  # volume: channels of the field's 1x1x1 render_conv (UniPAD: 32)
    vr_sdf_hidden: int = 16                # volume: SDF decoder width (UniPAD: 16)
    vr_sdf_blocks: int = 5                 # volume: SDF decoder blocks (UniPAD: 5)
    vr_rgb_hidden: int = 16                # volume: RGB decoder width
    vr_rgb_blocks: int = 3                 # volume: RGB decoder blocks (UniPAD: 3)
    vr_variance_init: float = 0.3          # volume: NeuS inverse deviation exp(10 v), v starts here (UniPAD: 0.3)
    vr_lidar_ratio: float = 0.5            # volume: share of the patches centred on LiDAR pixels when w_lidar_depth > 0
                                           # (UniPAD's point_ratio)
    # Gaussian decoder
    gs_hidden: int = 64                    # hidden width of the Gaussian decoder's per-voxel MLP
    sh_degree: int = 0                     # spherical-harmonics degree of the colour (0 = view-independent RGB)
    offset_scale: float = 0.25             # metres: centre offset = (sigmoid - 0.5) x this from the voxel centre
    scale_min: float = 0.1                 # metres: Gaussian scale = scale_min + (scale_max - scale_min) x sigmoid
    scale_max: float = 0.5                 # metres
    opacity_filter: bool = True            # tanh opacity, Gaussians <= 0 removed (paper); false = sigmoid, all kept
    opacity_init_bias: float = 0.2         # initial bias of the opacity output (tanh(0.2) = 0.2 at the start)
    gs_per_anchor: int = 1                 # Gaussians per voxel anchor, 1-4 (paper: 1; its Table 5: more do not help)
    gs_mean: str = "offset"                # offset (paper: from the anchor, within +-offset_scale / 2) | absolute
                                           # (regressed anywhere in the grid, the paper's Table 5 ablation)
    gs_scale: str = "learnable"            # learnable (in [scale_min, scale_max]) | fixed (gs_fixed_scale)
    gs_fixed_scale: float = 0.4            # metres, every axis of every Gaussian when gs_scale=fixed (Table 5: 0.4)
    gs_rotation: str = "learnable"         # learnable (unit quaternion) | fixed (identity, axis-aligned Gaussians)
    render_size: tuple = (96, 54)          # (W, H)
    near: float = 0.1                      # metres: nearest rendered / reprojected depth
    far: float = 100.0                     # metres: farthest
    tile_size: int = 4                     # small tiles waste fewer pixel evaluations on CPU (RESULTS.md)
    raster_backend: str = "auto"           # auto (compiled CPU path where it builds, gsplat on CUDA where installed,
                                           # else PyTorch) | torch (the pure-PyTorch definition) | cpp | gsplat
    # velocity head and warp
    use_velocity: bool = True              # the velocity head and the warped-volume loss L_vel
    vel_hidden: int = 32                   # hidden width of the velocity head
    vel_isolated: bool = True              # the paper: L_vel trains only the velocity head; False = the public
                                           # code, where L_vel also reaches the volume and the decoder
    warp_offset: int = 1                   # adjacent frame rendered from the warped volume
    warp_per_camera: bool = False           # exact per-camera target times (V warps + V renders) vs one warp
                                            # at the reference camera's time (moving objects off by v * <=40 ms)
    # losses
    use_photometric: bool = True           # the photometric-consistency loss L_pc
    w_img: float = 0.5                     # weight of L_img, the L1 of the current frame's render
    w_vel: float = 1.0                     # weight of L_vel, L1 of the warped volume's render vs the adjacent frame
    w_pc: float = 1.0                      # weight of L_pc, the Monodepth2 photometric consistency
    w_smooth: float = 0.0                  # edge-aware smoothness of the mean-normalised disparity (Monodepth2)
    w_lidar_depth: float = 0.0             # the paper's C+L rows (0 = camera-only, its main setting): L1 between
                                           # the rendered depth (over the far plane) and the key frame's LiDAR points
                                           # projected into each camera, over pixels with a point (key frames only)
    ssim_weight: float = 0.85              # SSIM share of the photometric error (Monodepth2: 0.85, the rest L1)
    pc_alpha_threshold: float = 0.5        # pixels with rendered alpha below this are left out of L_pc
    offsets: tuple = (-1, 1)               # adjacent camera sweeps that L_pc reprojects (-1 = previous, +1 = next)
    # research terms, NOT in the paper (0 is its objective); measured without a gain here (RESULTS.md, Studies)
    w_spatial: float = 0.0                 # photometric consistency between neighbouring cameras of the same frame
                                           # (GaussianOcc / SurroundDepth); also constrains objects moving with the ego
    w_vel_sparsity: float = 0.0            # L1 of the predicted velocity, a static-unless-shown prior (self-supervised
                                           # scene flow); trains only the velocity head when vel_isolated
    # training
    seed: int = 0                          # initialisation, data order and augmentation
    subset: float = 1.0                    # fraction of the training scenes (nested, by scene): pre-training's data,
                                           # a fine-tune's labelled scenes (finetune --labels)
    subset_seed: int = 0                   # the scene order of those fractions (sha256 of seed:scene_token)
    epochs: int = 12                       # passes over the training samples
    batch_size: int = 1                    # samples per forward pass and process
    global_batch: int = 0                  # samples per optimizer step over all ranks, kept by gradient accumulation
                                           # (global_batch / (ranks x batch_size) passes per step); 0 = ranks x batch_size
                                           # at the run's start. A resume on other ranks keeps the checkpoint's
    num_workers: int = 0                   # DataLoader worker processes per training process
    threads: int = 0                       # CPU threads of torch per training process (--threads); 0 = the machine's
                                           # cores shared out over ranks and loader workers (visionpad.threads)
    lr: float = 2e-3                        # cpu-tiny trains from scratch; light/paper use the paper's 2e-4
    backbone_lr_mult: float = 1.0           # paper: 0.1 (its backbone starts from ImageNet weights)
    weight_decay: float = 0.01             # AdamW weight decay
    warmup_steps: int = 20                 # linear learning-rate warm-up, then cosine decay
    min_lr_ratio: float = 1e-3             # final learning rate / lr
    grad_clip: float = 35.0                # gradient-norm clip
    max_steps: int = 0                      # 0 = epochs decide; bounds a run without changing the schedule
    schedule_steps: int = 0                 # length of the lr schedule; 0 = epochs x steps per epoch
    train_split: str = ""                   # devkit split of the training scenes; "" = the train split of the shards'
                                            # version (mini_train, train), so val scenes never train; "all" = every scene
    anchor: str = "keyframes"               # training samples: key frames (~2 Hz, the paper's) or every sweep (~12 Hz)
    nonfinite_patience: int = 5            # non-finite steps in a row before a run stops (each one is skipped)
    log_every: int = 10                    # steps between samples/s figures in metrics.jsonl (every step is logged)
    preview_every: int = 50                # steps between preview PNGs (0 = none)
    ckpt_every: int = 50                   # steps between last.pt checkpoints (0 = only at the end)
    tensorboard: bool = True               # TensorBoard event files in RUN/tensorboard (needs visionpad[tensorboard])
    eval_every: int = 0                    # steps between validations during training with the task's own metric
                                           # (0 = none); when on, best.pt is the best validated step (train.validation)
    eval_split: str = ""                   # devkit split validated; "" = the val split of the shards' version;
                                           # "holdout" = the run's held-out train scenes (holdout_scenes)
    holdout_scenes: int = 0                # train scenes held out of training, for checkpoint selection on them
                                           # (eval_split=holdout) without touching the val split: the last N in a
                                           # fixed order of their own, the same for every subset and seed
                                           # (datasets.subsets.holdout_scenes); the subset is drawn from the rest
    eval_max_samples: int = -1             # key frames validated, the split's first N in stored order (a fixed set);
                                           # -1 = the task's default (pre-training 16, fine-tunes the whole split)
    early_stop_patience: int = 0           # validations without improvement before the run stops (0 = never)
    bev_rot_deg: float = 0.0               # augmentation: random rotation of the ego frame about z, uniform in +-deg
    amp: bool = True                        # bf16 autocast of the networks on CUDA (geometry stays float32)
    amp_on_cpu: bool = False                # the same on CPU: tests the bf16 path without a GPU (slow on most CPUs)
    # downstream fine-tuning (``visionpad finetune``); pre-training ignores these
    task: str = "pretrain"                  # pretrain | detection | occupancy | map
    init: str = ""                          # fine-tune: "scratch" or the pre-training checkpoint the encoder loads
    bev_flip: bool = False                  # fine-tune augmentation: random BEV mirror of x and/or y
    det_hidden: int = 64                    # channels of the BEV detection head
    det_top_k: int = 100                    # peaks decoded per sample (the devkit allows 500)
    det_min_overlap: float = 0.1            # heatmap Gaussian radius: IoU a shifted box keeps (CenterPoint: 0.1)
    det_min_radius: int = 1                 # cells; CenterPoint uses 2 at its 0.6 m cells, here cells are 1 m
    w_det_heatmap: float = 1.0             # weight of the heatmap focal loss
    w_det_reg: float = 0.25                 # CenterPoint's weight of the regression L1
    occ_hidden: int = 32                    # channels of the occupancy head (3D conv + per-voxel MLP)
    occ_class_weights: str = "enet"         # enet (1 / ln(1.02 + class frequency) over the labelled scenes) | none
    w_occ_ce: float = 1.0                  # weight of the occupancy cross-entropy
    w_occ_lovasz: float = 0.0               # optional Lovasz-softmax term (a surrogate of 1 - IoU per class)
    map_canvas: str = "bevfusion"           # map task's BEV canvas: bevfusion ([-50, 50] m at 0.5 m) | uniad (200 x 200
                                            # over 102.4 m) | HALF:CELL metres (visionpad.map.canvas)
    map_hidden: int = 32                    # channels of the map segmentation head
    w_map: float = 1.0                      # weight of the map head's sigmoid focal loss
    map_focal_gamma: float = 2.0            # focal exponent (BEVFusion's segmentation head: 2; 0 = plain BCE)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def history_offsets(self) -> tuple[int, ...]:
        """Camera sweeps back of each historical input frame, nearest first (empty for one input frame)."""
        return tuple(k * self.input_frame_stride for k in range(1, self.input_frames))

    def decode_min_size(self) -> tuple[int, int] | None:
        """The smallest (W, H) the model reads an image at (backbone input and render target), for the
        dataset's reduced JPEG decode; None when ``reduced_decode`` is off."""
        if not self.reduced_decode:
            return None
        return (max(self.input_size[0], self.render_size[0]), max(self.input_size[1], self.render_size[1]))


PRESETS = {
    "cpu-tiny": {},
    "light": dict(backbone_depths=(3, 3, 9, 3), backbone_dims=(96, 192, 384, 768), feat_channels=128, feat_stride=16,
                  input_size=(800, 450), grid_min=(-54.0, -54.0, -5.0), grid_max=(54.0, 54.0, 3.0),
                  grid_dims=(128, 128, 5), voxel_channels=128, render_size=(320, 180), vel_hidden=64,
                  batch_size=1, warmup_steps=500, log_every=50, preview_every=500, ckpt_every=1000, lr=2e-4,
                  backbone_lr_mult=0.1, warp_per_camera=True),
    "paper": dict(backbone_depths=(3, 3, 27, 3), backbone_dims=(96, 192, 384, 768), backbone_drop_path=0.2,
                  feat_channels=256, feat_stride=16, input_size=(1600, 900), grid_min=(-54.0, -54.0, -5.0),
                  grid_max=(54.0, 54.0, 3.0), grid_dims=(180, 180, 5), voxel_channels=256, render_size=(640, 360),
                  vel_hidden=128, batch_size=1, warmup_steps=500, log_every=50, preview_every=1000, ckpt_every=2000,
                  lr=2e-4, backbone_lr_mult=0.1, warp_per_camera=True),
}
LOSS_PRESETS = {"paper": dict(w_img=0.5, w_vel=1.0, w_pc=1.0, w_smooth=0.0),
                "released-code": dict(w_img=0.15, w_vel=0.1, w_pc=10.0, w_smooth=0.001)}


class ConfigError(ValueError):
    pass


DECODERS = ("gaussian", "volume")  # the pre-training renderers (model.visionpad, model.volume_pad)

# renamed keys: old name -> new name (the old one is read with a one-line notice)
RENAMED = {"labels": "subset", "labels_seed": "subset_seed"}
# keys added after the first release, with the value that reproduces what a run saved before them did
ADDED = {"threads": 0, "tensorboard": False, "global_batch": 0, "map_canvas": "bevfusion", "map_hidden": 32,
         "w_map": 1.0, "map_focal_gamma": 2.0, "gs_per_anchor": 1, "gs_mean": "offset", "gs_scale": "learnable",
         "gs_fixed_scale": 0.4, "gs_rotation": "learnable", "eval_every": 0, "eval_split": "",
         "eval_max_samples": -1, "early_stop_patience": 0, "holdout_scenes": 0, "decoder": "gaussian",
         "vr_rays": 512, "vr_samples": 72, "vr_importance": 24, "vr_channels": 32, "vr_sdf_hidden": 16,
         "vr_sdf_blocks": 5, "vr_rgb_hidden": 16, "vr_rgb_blocks": 3, "vr_variance_init": 0.3, "vr_lidar_ratio": 0.5}
_NOTICED: set = set()


def _renamed(key: str) -> str:
    new = RENAMED.get(key)
    if new is None:
        return key
    if key not in _NOTICED:
        _NOTICED.add(key)
        logger.warning("config key %r is deprecated: it is now %r (the same nested scene fraction)", key, new)
    return new


def _coerce(f: dataclasses.Field, text: str):
    typ = f.type if isinstance(f.type, str) else f.type.__name__
    try:
        if typ == "bool":
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(text)
        if typ == "int":
            return int(text)
        if typ == "float":
            return float(text)
        if typ == "tuple":
            v = ast.literal_eval(text if text.strip().startswith(("(", "[")) else f"({text},)")
            return tuple(v)
        return text
    except (ValueError, SyntaxError):
        raise ConfigError(f"config key {f.name!r} expects {typ}, got {text!r}") from None


TASKS = ("pretrain", "detection", "occupancy", "map")


def make_config(preset: str = "cpu-tiny", overrides=(), loss_preset: str | None = None) -> Config:
    """Preset, then loss preset, then ``key=value`` overrides, in that order."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; presets: {sorted(PRESETS)}")
    cfg = Config(preset=preset, **PRESETS[preset])
    if loss_preset is not None:
        if loss_preset not in LOSS_PRESETS:
            raise ConfigError(f"unknown loss preset {loss_preset!r}; loss presets: {sorted(LOSS_PRESETS)}")
        cfg = dataclasses.replace(cfg, **LOSS_PRESETS[loss_preset])
    by_name = {f.name: f for f in fields(Config)}
    changes, spelled = {}, {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not key=value")
        k, v = item.split("=", 1)
        given = k.strip().replace("-", "_")
        k = _renamed(given)
        if k != given:
            spelled[k] = given
        if k not in by_name:
            # the key's initials (learning_rate -> lr), substrings (lr -> backbone_lr_mult), close spellings
            initials = "".join(w[0] for w in k.split("_") if w)
            close = list(dict.fromkeys([n for n in by_name if n == initials] +
                                       [n for n in by_name if k in n or n in k] +
                                       difflib.get_close_matches(k, list(by_name), n=3, cutoff=0.6)))[:5]
            raise ConfigError(f"unknown config key {k!r}" + (f" (did you mean {', '.join(close)}?)" if close else ""))
        changes[k] = _coerce(by_name[k], v.strip())
    cfg = dataclasses.replace(cfg, **changes)
    try:
        validate(cfg)
    except ConfigError as e:  # name a renamed key as the user wrote it
        msg = str(e)
        for new, old in spelled.items():
            msg = msg.replace(f"{new!r}", f"{new!r} (given as {old!r})")
        raise ConfigError(msg) from None
    return cfg


def override_keys(overrides) -> set[str]:
    """The config keys that ``key=value`` overrides set (renamed keys under their current name)."""
    return {_renamed(o.split("=", 1)[0].strip().replace("-", "_")) for o in overrides if "=" in o}


POSITIVE_INTS = ("input_frames", "input_frame_stride", "feat_channels", "feat_stride", "voxel_channels", "gs_hidden",
                 "vel_hidden", "tile_size", "batch_size", "log_every", "det_hidden", "det_top_k", "occ_hidden",
                 "map_hidden", "nonfinite_patience", "vr_samples", "vr_channels", "vr_sdf_hidden", "vr_sdf_blocks",
                 "vr_rgb_hidden", "vr_rgb_blocks")
NON_NEGATIVE = ("eval_every", "early_stop_patience", "holdout_scenes", "epochs", "warmup_steps", "max_steps", "schedule_steps",
                "num_workers", "threads", "global_batch", "preview_every",
                "ckpt_every", "seed", "subset_seed", "weight_decay", "grad_clip", "bev_rot_deg", "w_img", "w_vel",
                "w_pc", "w_smooth", "w_spatial", "w_vel_sparsity", "w_lidar_depth", "w_det_heatmap", "w_det_reg", "w_occ_ce",
                "w_occ_lovasz", "w_map", "map_focal_gamma", "backbone_drop_path", "vt_convs", "det_min_radius", "vr_importance")
POSITIVE_FLOATS = ("lr", "backbone_lr_mult", "near", "far", "offset_scale", "scale_max", "gs_fixed_scale")


def validate(cfg: Config) -> None:
    """Every value's range, checked once with the key named (a bad value is a ConfigError, never a crash later)."""
    def bad(key, want):
        raise ConfigError(f"config key {key!r} must be {want}, got {getattr(cfg, key)!r}")

    for k in POSITIVE_INTS:
        if getattr(cfg, k) < 1:
            bad(k, "an integer >= 1")
    for k in NON_NEGATIVE:
        if getattr(cfg, k) < 0:
            bad(k, ">= 0")
    for k in POSITIVE_FLOATS:
        if not getattr(cfg, k) > 0:
            bad(k, "> 0")
    for k in ("input_size", "render_size"):
        v = getattr(cfg, k)
        if len(v) != 2 or any(int(x) != x or x < 1 for x in v):
            bad(k, "(W, H) positive integers")
    if len(cfg.grid_dims) != 3 or any(int(x) != x or x < 1 for x in cfg.grid_dims):
        bad("grid_dims", "(X, Y, Z) positive integers")
    if len(cfg.grid_min) != 3 or len(cfg.grid_max) != 3 or any(hi <= lo for lo, hi in zip(cfg.grid_min, cfg.grid_max)):
        raise ConfigError(f"config keys 'grid_min' / 'grid_max' must be 3 numbers each with max > min on every axis, "
                          f"got {cfg.grid_min!r} / {cfg.grid_max!r}")
    if not cfg.far > cfg.near:
        bad("far", f"> near ({cfg.near})")
    if not 0 <= cfg.mask_ratio < 1:
        bad("mask_ratio", "in [0, 1)")
    if not 0 <= cfg.scale_min < cfg.scale_max:
        bad("scale_min", f"in [0, scale_max = {cfg.scale_max})")
    from visionpad.model.gaussian_decoder import MAX_PER_ANCHOR, MEANS, ROTATIONS, SCALES

    if int(cfg.gs_per_anchor) != cfg.gs_per_anchor or not 1 <= cfg.gs_per_anchor <= MAX_PER_ANCHOR:
        bad("gs_per_anchor", f"an integer in 1..{MAX_PER_ANCHOR}")
    for k, allowed in (("gs_mean", MEANS), ("gs_scale", SCALES), ("gs_rotation", ROTATIONS)):
        if getattr(cfg, k) not in allowed:
            bad(k, " | ".join(allowed))
    if cfg.decoder not in DECODERS:
        bad("decoder", " | ".join(DECODERS))
    if int(cfg.vr_rays) != cfg.vr_rays or cfg.vr_rays < 9:
        bad("vr_rays", "an integer >= 9 (one 3x3 patch)")
    if cfg.vr_samples < 2:
        bad("vr_samples", "an integer >= 2 (one interval)")
    if not 0 <= cfg.vr_lidar_ratio <= 1:
        bad("vr_lidar_ratio", "in [0, 1]")
    if cfg.decoder == "volume":
        if cfg.w_spatial > 0:
            raise ConfigError("config key 'w_spatial' needs whole rendered images: decoder=volume renders sampled "
                              "patches only (set it to 0 or use decoder=gaussian)")
        if cfg.render_size[0] < 3 or cfg.render_size[1] < 3:
            bad("render_size", "at least 3 x 3 with decoder=volume (its 3x3 patches)")
    if int(cfg.eval_max_samples) != cfg.eval_max_samples or cfg.eval_max_samples < -1 or cfg.eval_max_samples == 0:
        bad("eval_max_samples", "-1 (the task's default) or an integer >= 1")
    if cfg.eval_split == "holdout" and not cfg.holdout_scenes:
        bad("eval_split", "a split name, or 'holdout' with holdout_scenes > 0")
    if cfg.early_stop_patience and not cfg.eval_every:
        bad("early_stop_patience", "0 unless eval_every > 0 (it counts validations)")
    if not 0 < cfg.min_lr_ratio <= 1:
        bad("min_lr_ratio", "in (0, 1]")
    if not 0 <= cfg.ssim_weight <= 1:
        bad("ssim_weight", "in [0, 1]")
    if not 0 <= cfg.pc_alpha_threshold < 1:
        bad("pc_alpha_threshold", "in [0, 1)")
    if not cfg.offsets or any(int(o) != o or o == 0 for o in cfg.offsets):
        bad("offsets", "non-zero integers, at least one")
    if int(cfg.warp_offset) != cfg.warp_offset or cfg.warp_offset == 0:
        bad("warp_offset", "a non-zero integer")
    if cfg.raster_backend not in RASTER_BACKENDS:
        bad("raster_backend", " | ".join(RASTER_BACKENDS))
    if cfg.anchor not in ("keyframes", "sweeps"):
        bad("anchor", "'keyframes' or 'sweeps'")
    if cfg.task not in TASKS:
        bad("task", f"one of {TASKS}")
    if cfg.occ_class_weights not in ("enet", "none"):
        bad("occ_class_weights", "'enet' or 'none'")
    if not 0 < cfg.subset <= 1:
        bad("subset", "a fraction in (0, 1]")
    if not 0 < cfg.det_min_overlap < 1:
        bad("det_min_overlap", "in (0, 1)")
    from visionpad.map.canvas import parse_canvas

    try:
        parse_canvas(cfg.map_canvas)
    except ValueError as e:
        raise ConfigError(f"config key 'map_canvas': {e}") from None


def upgrade_dict(d: dict) -> dict:
    """A saved config (config.json, a checkpoint's) in the current keys: renamed keys under their new names (a
    fine-tune saved ``labels`` for what is now ``subset``), keys added since with their ``ADDED`` values."""
    d = dict(d)
    if "labels" in d:  # the earlier fine-tune fraction; pre-training runs kept theirs in subset
        labels, labels_seed = d.pop("labels"), d.pop("labels_seed", 0)
        if d.get("task", "pretrain") != "pretrain":
            d["subset"], d["subset_seed"] = labels, labels_seed
    return {**ADDED, **d}


def config_from_dict(d: dict) -> Config:
    """The Config of a saved dict (``upgrade_dict`` first); a missing or unknown key is a ConfigError."""
    d = upgrade_dict(d)
    by_name = {f.name for f in fields(Config)}
    unknown, missing = set(d) - by_name, by_name - set(d)
    if unknown or missing:
        raise ConfigError("not a config of this toolkit: " + ", ".join(
            x for x in (f"unknown keys {sorted(unknown)}" if unknown else "",
                        f"missing keys {sorted(missing)}" if missing else "") if x))
    return Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def save_config(cfg: Config, path) -> None:
    atomic_write_json(path, cfg.to_dict())
