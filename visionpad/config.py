"""One flat, typed configuration with presets and ``key=value`` overrides (unknown keys are errors).

Presets: ``paper`` (the paper's scale; GPU), ``light`` (a single-GPU scale), ``cpu-tiny``
(trains in minutes on 2 CPU cores, on the synthetic world). Loss-weight presets: ``paper``
(0.5, 1, 1) and ``released-code`` (0.15, 0.1, 10), the weights of the public rebuttal code.

Every key is declared once, with :func:`key`: its default, its section, its meaning, its bounds and its check;
``visionpad config show`` and docs/configuration.md are generated from those declarations (``config_doc``), and
:func:`validate` applies them. The config is read in one place, ``visionpad.train.build`` (and each task's folder
for its head), which gives every module and loss the plain settings it uses; nothing below the training recipes
holds a Config. Renamed keys keep working with a one-line notice (``RENAMED``); a config saved before a key existed
reads it as the value that reproduces the earlier behaviour (the key's ``absent``), and nothing else is filled in.
This module imports nothing of the toolkit's other packages.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import logging
from dataclasses import dataclass, field, fields
from typing import Callable

from visionpad.io_utils import atomic_write_json

logger = logging.getLogger(__name__)


class ConfigError(ValueError):
    pass


# the sections of the configuration (config show and docs/configuration.md list the keys by section)
RUN = "run"
ENCODER = "encoder: image backbone (ConvNeXt, timm parameter names), neck, voxel grid and view transform (the first " \
          "camera's ego frame)"
DECODER = "pre-training decoder: the Gaussians (decoder=gaussian) or the volume-rendered field (decoder=volume)"
RENDER = "rendering"
VELOCITY = "velocity head and warp"
LOSSES = "pre-training losses (research terms w_spatial, w_vel_sparsity are not the paper's: 0 is its objective)"
SCHEDULE = "training schedule, data and logging"
VALIDATION = "validation during training"
FINETUNE = "fine-tuning (visionpad finetune; pre-training ignores these)"
DETECTION = "detection head"
OCCUPANCY = "occupancy head"
MAP = "map segmentation head"
SAME = object()   # ``absent``: a config saved before the key existed reads its default

DECODERS = ("gaussian", "volume")  # the pre-training renderers (model.visionpad, model.volume_pad)
# raster backends (visionpad.render.constants.BACKENDS, which dispatches them; a test keeps the two equal)
RASTER_BACKENDS = ("auto", "torch", "cpp", "gsplat")
# map canvases by name (visionpad.map.canvas.CANVASES; a test keeps the two equal) or HALF:CELL in metres
MAP_CANVASES = ("bevfusion", "uniad")
MAX_PER_ANCHOR = 4   # gs_per_anchor: the paper's Table 5 tries 1-4 (model.gaussian_decoder.MAX_PER_ANCHOR)


def key(default, section: str, doc: str, *, at_least=None, above=None, choices=None, within=None,
        check: Callable | None = None, absent=None, encoder: bool = False):
    """A config key: ``default`` and its ``section``; ``doc`` its meaning; bounds: ``at_least`` (value >= it),
    ``above`` (value > it), ``choices``, ``within`` an interval written "[lo, hi)" (brackets as in maths); ``check``
    a function of the whole config returning what the value must be (None when it is fine); ``absent`` the value a
    config saved before the key existed reads (``SAME``: its default; None: the key is as old as the config);
    ``encoder``: the key fixes the encoder's parameters or the meaning of its volume, so that a checkpoint's encoder
    loads only into a model with the same value (``ENCODER_KEYS``, ``train.encoder_init``)."""
    return field(default=default, metadata={"section": section, "doc": doc, "at_least": at_least, "above": above,
                                            "choices": choices, "within": within, "check": check, "absent": absent,
                                            "encoder": encoder})


# bounds that keep a checkpoint's config from asking for a network that takes hours to build: the paper's ConvNeXt-S
# has 27 blocks in its third stage and 768 channels in its last
MAX_BLOCKS = 64
MAX_CHANNELS = 4096


def _backbone_depths(c):
    """4 integers in [1, 64] (MAX_BLOCKS)"""
    v = c.backbone_depths
    if len(v) != 4 or any(not isinstance(x, int) or isinstance(x, bool) or not 1 <= x <= MAX_BLOCKS for x in v):
        return f"4 integers in [1, {MAX_BLOCKS}]"


def _backbone_dims(c):
    """4 integers in [1, 4096] (MAX_CHANNELS)"""
    v = c.backbone_dims
    if len(v) != 4 or any(not isinstance(x, int) or isinstance(x, bool) or not 1 <= x <= MAX_CHANNELS for x in v):
        return f"4 integers in [1, {MAX_CHANNELS}]"


def _vt_convs(c):
    """an integer in [0, 64] (MAX_BLOCKS)"""
    if not 0 <= c.vt_convs <= MAX_BLOCKS:
        return f"an integer in [0, {MAX_BLOCKS}]"


def _size_wh(c):
    """(W, H) positive integers"""
    return _sizes(c, "input_size")


def _render_size(c):
    """(W, H) positive integers; at least 3 x 3 with decoder=volume"""
    if _sizes(c, "render_size"):
        return "(W, H) positive integers"
    if c.decoder == "volume" and (c.render_size[0] < 3 or c.render_size[1] < 3):
        return "at least 3 x 3 with decoder=volume (its 3x3 patches)"


def _sizes(c, k):
    v = getattr(c, k)
    if len(v) != 2 or any(int(x) != x or x < 1 for x in v):
        return "(W, H) positive integers"


# the most voxels a grid may have: 100x the paper's 180 x 180 x 5 (a checkpoint's config that asks for more is
# refused before its volume is allocated)
MAX_GRID_CELLS = 1 << 24


def _grid_dims(c):
    """(X, Y, Z) positive integers, at most 16,777,216 voxels (MAX_GRID_CELLS)"""
    if len(c.grid_dims) != 3 or any(int(x) != x or x < 1 for x in c.grid_dims):
        return "(X, Y, Z) positive integers"
    if c.grid_dims[0] * c.grid_dims[1] * c.grid_dims[2] > MAX_GRID_CELLS:
        return f"(X, Y, Z) of at most {MAX_GRID_CELLS} voxels"


def _grid_bounds(c):
    """3 numbers, above grid_min on every axis"""
    if len(c.grid_min) != 3 or len(c.grid_max) != 3 or any(hi <= lo for lo, hi in zip(c.grid_min, c.grid_max)):
        raise ConfigError(f"config keys 'grid_min' / 'grid_max' must be 3 numbers each with max > min on every axis, "
                          f"got {c.grid_min!r} / {c.grid_max!r}")


def _far(c):
    """> near"""
    return None if c.far > c.near else f"> near ({c.near})"


def _scale_min(c):
    """in [0, scale_max)"""
    return None if 0 <= c.scale_min < c.scale_max else f"in [0, scale_max = {c.scale_max})"


def _gs_per_anchor(c):
    """an integer in 1..4"""
    if int(c.gs_per_anchor) != c.gs_per_anchor or not 1 <= c.gs_per_anchor <= MAX_PER_ANCHOR:
        return f"an integer in 1..{MAX_PER_ANCHOR}"


def _vr_rays(c):
    """an integer >= 9 (one 3x3 patch)"""
    return None if int(c.vr_rays) == c.vr_rays and c.vr_rays >= 9 else "an integer >= 9 (one 3x3 patch)"


def _vr_samples(c):
    """an integer >= 2"""
    return None if c.vr_samples >= 2 else "an integer >= 2 (one interval)"


def _w_spatial(c):
    """0 with decoder=volume"""
    if c.decoder == "volume" and c.w_spatial > 0:
        raise ConfigError("config key 'w_spatial' needs whole rendered images: decoder=volume renders sampled "
                          "patches only (set it to 0 or use decoder=gaussian)")


def _eval_max_samples(c):
    """-1 or an integer >= 1"""
    v = c.eval_max_samples
    if int(v) != v or v < -1 or v == 0:
        return "-1 (the task's default) or an integer >= 1"


def _backbone_init(c):
    """\"\", or a file while init is \"\" or \"scratch\" (a pre-training checkpoint's encoder sets the backbone itself)"""
    return None if not c.backbone_init or c.init in ("", "scratch") else \
        "\"\" with init=CHECKPOINT: the checkpoint's encoder sets the backbone; use one of them"


def _cameras(c):
    """comma-separated channel names, each named once"""
    names = c.camera_names()
    return None if all(names) and len(set(names)) == len(names) else "comma-separated channel names, each once"


def _eval_split(c):
    """'holdout' needs holdout_scenes > 0"""
    if c.eval_split == "holdout" and not c.holdout_scenes:
        return "a split name, or 'holdout' with holdout_scenes > 0"


def _early_stop_patience(c):
    """0 unless eval_every > 0"""
    if c.early_stop_patience and not c.eval_every:
        return "0 unless eval_every > 0 (it counts validations)"


def _offsets(c):
    """non-zero integers, at least one"""
    if not c.offsets or any(int(o) != o or o == 0 for o in c.offsets):
        return "non-zero integers, at least one"


def _warp_offset(c):
    """a non-zero integer"""
    return None if int(c.warp_offset) == c.warp_offset and c.warp_offset != 0 else "a non-zero integer"


def _task_name(c):  # which names are tasks is the registry's (visionpad.train.tasks.get_task)
    """a registered task"""
    return None if c.task.isidentifier() else "the name of a registered task"


def _map_canvas(c):
    """bevfusion / uniad / HALF:CELL with 2*HALF a multiple of CELL"""
    if c.map_canvas in MAP_CANVASES:
        return None
    try:
        half, cell = (float(x) for x in c.map_canvas.split(":"))
        if half > 0 and cell > 0 and abs(round(2 * half / cell) - 2 * half / cell) < 1e-6:
            return None
    except ValueError:
        pass
    return f"one of {list(MAP_CANVASES)} or HALF:CELL with 2*HALF a multiple of CELL (e.g. 25:0.25)"


@dataclass
class Config:
    preset: str = key("cpu-tiny", RUN, "the preset these values started from (cpu-tiny | light | paper)")
    backbone_init: str = key("", ENCODER, "a ConvNeXt checkpoint (timm, facebook, mmpretrain or SparK names) the "
        "backbone starts from when a run starts (ImageNet weights; with init=scratch for a fine-tune); \"\" = random",
        check=_backbone_init, absent=SAME)
    backbone_depths: tuple = key((1, 1, 2, 1), ENCODER, "ConvNeXt blocks per stage", check=_backbone_depths,
                                 encoder=True)
    backbone_dims: tuple = key((16, 32, 64, 128), ENCODER, "ConvNeXt channels per stage", check=_backbone_dims,
                               encoder=True)
    backbone_drop_path: float = key(0.0, ENCODER, "stochastic depth rate of the backbone (paper: 0.2)", at_least=0)
    feat_channels: int = key(32, ENCODER, "channels of the neck's image features", at_least=1, encoder=True)
    feat_stride: int = key(8, ENCODER, "image pixels per feature-map cell", at_least=1, encoder=True)
    input_size: tuple = key((160, 90), ENCODER, "(W, H) the backbone sees; images are resized to it", check=_size_wh,
        encoder=True)
    reduced_decode: bool = key(True, ENCODER, "decode JPEGs at 1/2, 1/4 or 1/8 (libjpeg DCT scaling) where the input "
        "and render sizes need no more pixels; false = decode every pixel")
    mask_ratio: float = key(0.3, ENCODER, "backbone-input masking during pre-training (0 = off)", within="[0, 1)")
    mask_patch: int = key(32, ENCODER, "size of a masked square, input pixels")
    grid_min: tuple = key((-24.0, -24.0, -1.0), ENCODER, "layer centres at z = 0, 2, 4, 6: the ground lies on a layer",
        encoder=True)
    grid_max: tuple = key((24.0, 24.0, 7.0), ENCODER, "metres, ego frame (exclusive upper faces)", check=_grid_bounds,
        encoder=True)
    grid_dims: tuple = key((48, 48, 4), ENCODER, "(X, Y, Z)", check=_grid_dims, encoder=True)
    voxel_channels: int = key(32, ENCODER, "channels of the volume V", at_least=1, encoder=True)
    vt_convs: int = key(2, ENCODER, "3D convolutions after lifting image features into the volume", at_least=0,
        check=_vt_convs, encoder=True)
    input_frames: int = key(1, ENCODER, "frames the encoder sees: the current one plus input_frames - 1 historical "
        "camera sweeps (the paper's CS rows: 3 = two historical frames), each encoded in its own ego frame, warped "
        "into the current one, fused", at_least=1, encoder=True)
    input_frame_stride: int = key(1, ENCODER, "camera sweeps between input frames (1 = consecutive, ~1/12 s, as "
        "UniPAD's and VisionPAD's cam_sweeps; 6 ~ one key-frame interval)", at_least=1, encoder=True)
    decoder: str = key("gaussian", DECODER, "gaussian (VisionPAD: Gaussians splatted) | volume (the UniPAD-style "
        "arm: an SDF / colour field volume-rendered along sampled rays, model.volume_pad)", choices=DECODERS,
        absent=SAME)
    vr_rays: int = key(512, DECODER, "volume: pixels rendered per camera and frame in training (UniPAD: 512), as "
        "whole 3x3 patches (vr_rays // 9 of them: the photometric SSIM window)", check=_vr_rays, absent=SAME)
    vr_samples: int = key(72, DECODER, "volume: uniform section points per ray (UniPAD: 72)",
        at_least=1, check=_vr_samples, absent=SAME)
    vr_importance: int = key(24, DECODER, "volume: importance samples per ray from the coarse weights (UniPAD: 24)",
        at_least=0, absent=SAME)
    vr_channels: int = key(32, DECODER, "volume: channels of the field's 1x1x1 render_conv (UniPAD: 32)", at_least=1,
        absent=SAME)
    vr_sdf_hidden: int = key(16, DECODER, "volume: SDF decoder width (UniPAD: 16)", at_least=1, absent=SAME)
    vr_sdf_blocks: int = key(5, DECODER, "volume: SDF decoder blocks (UniPAD: 5)", at_least=1, absent=SAME)
    vr_rgb_hidden: int = key(16, DECODER, "volume: RGB decoder width", at_least=1, absent=SAME)
    vr_rgb_blocks: int = key(3, DECODER, "volume: RGB decoder blocks (UniPAD: 3)", at_least=1, absent=SAME)
    vr_variance_init: float = key(0.3, DECODER, "volume: NeuS inverse deviation exp(10 v), v starts here (UniPAD: 0.3)",
        absent=SAME)
    vr_lidar_ratio: float = key(0.5, DECODER, "volume: share of the patches centred on LiDAR pixels when "
        "w_lidar_depth > 0 (UniPAD's point_ratio)", within="[0, 1]", absent=SAME)
    gs_hidden: int = key(64, DECODER, "hidden width of the Gaussian decoder's per-voxel MLP", at_least=1)
    sh_degree: int = key(0, DECODER, "spherical-harmonics degree of the colour (0 = view-independent RGB)")
    offset_scale: float = key(0.25, DECODER, "metres: centre offset = (sigmoid - 0.5) x this from the voxel centre",
        above=0)
    scale_min: float = key(0.1, DECODER, "metres: Gaussian scale = scale_min + (scale_max - scale_min) x sigmoid",
        check=_scale_min)
    scale_max: float = key(0.5, DECODER, "metres", above=0)
    opacity_filter: bool = key(True, DECODER, "tanh opacity, Gaussians <= 0 removed (paper); false = sigmoid, all kept")
    opacity_init_bias: float = key(0.2, DECODER, "initial bias of the opacity output (tanh(0.2) = 0.2 at the start)")
    gs_per_anchor: int = key(1, DECODER, "Gaussians per voxel anchor, 1-4 (paper: 1; its Table 5: more do not help)",
        check=_gs_per_anchor, absent=SAME)
    gs_mean: str = key("offset", DECODER, "offset (paper: from the anchor, within +-offset_scale / 2) | absolute "
        "(regressed anywhere in the grid, the paper's Table 5 ablation)", choices=("offset", "absolute"), absent=SAME)
    gs_scale: str = key("learnable", DECODER, "learnable (in [scale_min, scale_max]) | fixed (gs_fixed_scale)",
        choices=("learnable", "fixed"), absent=SAME)
    gs_fixed_scale: float = key(0.4, DECODER, "metres, every axis of every Gaussian when gs_scale=fixed (Table 5: "
        "0.4)", above=0, absent=SAME)
    gs_rotation: str = key("learnable", DECODER, "learnable (unit quaternion) | fixed (identity, axis-aligned "
        "Gaussians)", choices=("learnable", "fixed"), absent=SAME)
    render_size: tuple = key((96, 54), RENDER, "(W, H)", check=_render_size)
    near: float = key(0.1, RENDER, "metres: nearest rendered / reprojected depth", above=0)
    far: float = key(100.0, RENDER, "metres: farthest", above=0, check=_far)
    tile_size: int = key(4, RENDER, "tile edge in pixels: small tiles waste fewer pixel evaluations on CPU "
        "(benchmarks/results/rendering.md)", at_least=1)
    raster_backend: str = key("auto", RENDER, "auto (compiled CPU path where it builds, gsplat on CUDA where "
        "installed, else PyTorch) | torch (the pure-PyTorch definition) | cpp | gsplat", choices=RASTER_BACKENDS)
    use_velocity: bool = key(True, VELOCITY, "the velocity head and the warped-volume loss L_vel")
    vel_hidden: int = key(32, VELOCITY, "hidden width of the velocity head", at_least=1)
    vel_isolated: bool = key(True, VELOCITY, "the paper: L_vel trains only the velocity head; False = the public "
        "code, where L_vel also reaches the volume and the decoder")
    warp_offset: int = key(1, VELOCITY, "adjacent frame rendered from the warped volume", check=_warp_offset)
    warp_per_camera: bool = key(False, VELOCITY, "exact per-camera target times (V warps + V renders) vs one warp at "
        "the reference camera's time (moving objects off by v * <=40 ms)")
    use_photometric: bool = key(True, LOSSES, "the photometric-consistency loss L_pc")
    w_img: float = key(0.5, LOSSES, "weight of L_img, the L1 of the current frame's render", at_least=0)
    w_vel: float = key(1.0, LOSSES, "weight of L_vel, L1 of the warped volume's render vs the adjacent frame",
        at_least=0)
    w_pc: float = key(1.0, LOSSES, "weight of L_pc, the Monodepth2 photometric consistency", at_least=0)
    w_smooth: float = key(0.0, LOSSES, "edge-aware smoothness of the mean-normalised disparity (Monodepth2)",
        at_least=0)
    w_lidar_depth: float = key(0.0, LOSSES, "the paper's C+L rows (0 = camera-only, its main setting): L1 between "
        "the rendered depth (over the far plane) and the key frame's LiDAR points projected into each camera, over "
        "pixels with a point (key frames only)", at_least=0)
    ssim_weight: float = key(0.85, LOSSES, "SSIM share of the photometric error (Monodepth2: 0.85, the rest L1)",
        within="[0, 1]")
    pc_alpha_threshold: float = key(0.5, LOSSES, "pixels with rendered alpha below this are left out of L_pc",
        within="[0, 1)")
    offsets: tuple = key((-1, 1), LOSSES, "adjacent camera sweeps that L_pc reprojects (-1 = previous, +1 = next)",
        check=_offsets)
    w_spatial: float = key(0.0, LOSSES, "photometric consistency between neighbouring cameras of the same frame "
        "(GaussianOcc / SurroundDepth); also constrains objects moving with the ego", at_least=0, check=_w_spatial)
    w_vel_sparsity: float = key(0.0, LOSSES, "L1 of the predicted velocity, a static-unless-shown prior "
        "(self-supervised scene flow); trains only the velocity head when vel_isolated", at_least=0)
    seed: int = key(0, SCHEDULE, "initialisation, data order and augmentation", at_least=0)
    subset: float = key(1.0, SCHEDULE, "fraction of the training scenes (nested, by scene): pre-training's data, a "
        "fine-tune's labelled scenes (finetune --labels)", within="(0, 1]")
    subset_seed: int = key(0, SCHEDULE, "the scene order of those fractions (sha256 of seed:scene_token)", at_least=0)
    epochs: int = key(12, SCHEDULE, "passes over the training samples", at_least=0)
    batch_size: int = key(1, SCHEDULE, "samples per forward pass and process", at_least=1)
    global_batch: int = key(0, SCHEDULE, "samples per optimizer step over all ranks, kept by gradient accumulation "
        "(global_batch / (ranks x batch_size) passes per step); 0 = ranks x batch_size at the run's start. A resume "
        "on other ranks keeps the checkpoint's", at_least=0, absent=SAME)
    num_workers: int = key(0, SCHEDULE, "DataLoader worker processes per training process", at_least=0)
    threads: int = key(0, SCHEDULE, "CPU threads of torch per training process (--threads); 0 = the machine's cores "
        "shared out over ranks and loader workers (visionpad.threads)", at_least=0, absent=SAME)
    lr: float = key(2e-3, SCHEDULE, "cpu-tiny trains from scratch; light/paper use the paper's 2e-4", above=0)
    backbone_lr_mult: float = key(1.0, SCHEDULE, "the backbone's learning rate / lr; paper: 0.1, its backbone starts "
        "from ImageNet weights (backbone_init)", above=0)
    weight_decay: float = key(0.01, SCHEDULE, "AdamW weight decay", at_least=0)
    warmup_steps: int = key(20, SCHEDULE, "linear learning-rate warm-up, then cosine decay", at_least=0)
    min_lr_ratio: float = key(1e-3, SCHEDULE, "final learning rate / lr", within="(0, 1]")
    grad_clip: float = key(35.0, SCHEDULE, "gradient-norm clip", at_least=0)
    max_steps: int = key(0, SCHEDULE, "0 = epochs decide; bounds a run without changing the schedule", at_least=0)
    schedule_steps: int = key(0, SCHEDULE, "length of the lr schedule; 0 = epochs x steps per epoch", at_least=0)
    train_split: str = key("", SCHEDULE, "devkit split of the training scenes; \"\" = the train split of the shards' "
        "version (mini_train, train), so val scenes never train; \"all\" = every scene")
    cameras: str = key("", SCHEDULE, "cameras read, comma-separated channel names (\"\" = every camera of the "
        "shards, nuScenes six first, then others by name; the first is the reference camera)", check=_cameras,
        absent=SAME)
    max_gap_ms: float = key(0.0, SCHEDULE, "longest step from an image to its adjacent frame; 0 = auto: 200 ms (a "
        "dropped 12 Hz sweep), or 1.5 x the key-frame gap where the shards hold key frames only", at_least=0,
        absent=SAME)
    anchor: str = key("keyframes", SCHEDULE, "training samples: key frames (~2 Hz, the paper's) or every sweep (~12 "
        "Hz)", choices=("keyframes", "sweeps"))
    verify_at: str = key("first-read", SCHEDULE, "when a local shard file is hashed and validated: first-read (by the "
        "process that first reads it, before any sample of it is used: a rank starts without waiting for shards it "
        "will not read) or open (every file before the first step)", choices=("first-read", "open"), absent=SAME)
    nonfinite_patience: int = key(5, SCHEDULE, "non-finite steps in a row before a run stops (each one is skipped)",
        at_least=1)
    log_every: int = key(10, SCHEDULE, "steps between samples/s figures in metrics.jsonl (every step is logged)",
        at_least=1)
    preview_every: int = key(50, SCHEDULE, "steps between preview PNGs (0 = none)", at_least=0)
    ckpt_every: int = key(50, SCHEDULE, "steps between last.pt checkpoints (0 = only at the end)", at_least=0)
    tensorboard: bool = key(True, SCHEDULE, "TensorBoard event files in RUN/tensorboard (needs visionpad[tensorboard])",
        absent=False)
    eval_every: int = key(0, VALIDATION, "steps between validations during training with the task's own metric (0 = "
        "none); when on, best.pt is the best validated step (the task's validator)", at_least=0, absent=SAME)
    eval_split: str = key("", VALIDATION, "devkit split validated; \"\" = the val split of the shards' version; "
        "\"holdout\" = the run's held-out train scenes (holdout_scenes)", check=_eval_split, absent=SAME)
    holdout_scenes: int = key(0, VALIDATION, "train scenes held out of training, for checkpoint selection on them "
        "(eval_split=holdout) without touching the val split: the last N in a fixed order of their own, the same for "
        "every subset and seed (datasets.subsets.holdout_scenes); the subset is drawn from the rest", at_least=0,
        absent=SAME)
    eval_max_samples: int = key(-1, VALIDATION, "key frames validated, the split's first N in stored order (a fixed "
        "set); -1 = the task's default (pre-training 16, fine-tunes the whole split)", check=_eval_max_samples,
        absent=SAME)
    early_stop_patience: int = key(0, VALIDATION, "validations without improvement before the run stops (0 = never)",
        at_least=0, check=_early_stop_patience, absent=SAME)
    bev_rot_deg: float = key(0.0, SCHEDULE, "augmentation: random rotation of the ego frame about z, uniform in "
        "+-deg", at_least=0)
    amp: bool = key(True, SCHEDULE, "bf16 autocast of the networks on CUDA (geometry stays float32)")
    amp_on_cpu: bool = key(False, SCHEDULE, "the same on CPU: tests the bf16 path without a GPU (slow on most CPUs)")
    task: str = key("pretrain", FINETUNE, "a registered task (a folder of train/tasks/)", check=_task_name)
    init: str = key("", FINETUNE, "fine-tune: \"scratch\" or the pre-training checkpoint the encoder loads")
    bev_flip: bool = key(False, FINETUNE, "fine-tune augmentation: random BEV mirror of x and/or y")
    class_map: str = key("", DETECTION, "JSON file {category: detection class or null} for tables whose categories "
        "are not nuScenes' (Lyft: docs/examples/lyft_class_map.json); \"\" = the devkit's mapping", absent=SAME)
    det_hidden: int = key(64, DETECTION, "channels of the BEV detection head", at_least=1)
    det_top_k: int = key(100, DETECTION, "peaks decoded per sample (the devkit allows 500)", at_least=1)
    det_min_overlap: float = key(0.1, DETECTION, "heatmap Gaussian radius: IoU a shifted box keeps (CenterPoint: "
        "0.1)", within="(0, 1)")
    det_min_radius: int = key(1, DETECTION, "cells; CenterPoint uses 2 at its 0.6 m cells, here cells are 1 m",
        at_least=0)
    w_det_heatmap: float = key(1.0, DETECTION, "weight of the heatmap focal loss", at_least=0)
    w_det_reg: float = key(0.25, DETECTION, "CenterPoint's weight of the regression L1", at_least=0)
    occ_hidden: int = key(32, OCCUPANCY, "channels of the occupancy head (3D conv + per-voxel MLP)", at_least=1)
    occ_class_weights: str = key("enet", OCCUPANCY, "enet (1 / ln(1.02 + class frequency) over the labelled scenes) "
        "| none", choices=("enet", "none"))
    w_occ_ce: float = key(1.0, OCCUPANCY, "weight of the occupancy cross-entropy", at_least=0)
    w_occ_lovasz: float = key(0.0, OCCUPANCY, "optional Lovasz-softmax term (a surrogate of 1 - IoU per class)",
        at_least=0)
    map_canvas: str = key("bevfusion", MAP, "map task's BEV canvas: bevfusion ([-50, 50] m at 0.5 m) | uniad (200 x "
        "200 over 102.4 m) | HALF:CELL metres (visionpad.map.canvas)", check=_map_canvas, absent=SAME)
    map_masks: str = key("published", MAP, "map ground truth: published (BEVFusion's masks as the devkit's "
        "get_map_mask draws them, UniAD's thing classes as its preprocess_map draws them) | centre-inside (a cell "
        "in a polygon when its centre is, on a line within one cell; thinner, shared by no published number) "
        "(visionpad.map.targets)", choices=("published", "centre-inside"), absent="centre-inside")
    map_hidden: int = key(32, MAP, "channels of the map segmentation head", at_least=1, absent=SAME)
    w_map: float = key(1.0, MAP, "weight of the map head's sigmoid focal loss", at_least=0, absent=SAME)
    map_focal_gamma: float = key(2.0, MAP, "focal exponent (BEVFusion's segmentation head: 2; 0 = plain BCE)",
        at_least=0, absent=SAME)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def camera_names(self) -> tuple[str, ...]:
        """The ``cameras`` key as names (() = every camera of the shards)."""
        return tuple(n.strip() for n in self.cameras.split(",")) if self.cameras.strip() else ()

    def max_gap_us(self) -> int | None:
        """The ``max_gap_ms`` key in microseconds (None = the dataset's automatic rule)."""
        return int(round(self.max_gap_ms * 1000)) if self.max_gap_ms > 0 else None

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
# pre-training recipes (``pretrain --recipe``): a loss preset and the keys set beside a size preset. ``measured`` is
# the recipe every pre-training figure of benchmarks/results was made with (the released code's weights, no
# backbone-input masking) and the default of ``visionpad pretrain``; ``paper`` is the paper's text (its weights, 30 %
# masking).
RECIPES = {"measured": ("released-code", ("mask_ratio=0",)), "paper": ("paper", ("mask_ratio=0.3",))}
DEFAULT_RECIPE = "measured"


def recipe(name: str) -> tuple[str, tuple]:
    """(loss preset, key=value overrides) of a pre-training recipe."""
    if name not in RECIPES:
        raise ConfigError(f"unknown recipe {name!r}; recipes: {', '.join(sorted(RECIPES))}")
    return RECIPES[name]


# renamed keys: old name -> new name (the old one is read with a one-line notice)
RENAMED = {"labels": "subset", "labels_seed": "subset_seed"}
# the keys that fix the encoder (``key(encoder=True)``): an --init checkpoint's must equal the run's
ENCODER_KEYS = tuple(f.name for f in fields(Config) if f.metadata["encoder"])
# keys added after the first release: the value a config saved before them reads (their ``absent``)
ADDED = {f.name: f.default if f.metadata["absent"] is SAME else f.metadata["absent"]
         for f in fields(Config) if f.metadata["absent"] is not None}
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


def _typed(f: dataclasses.Field, v):
    """A typed value of key ``f`` as the field's type (an int where a float is expected becomes a float)."""
    typ = f.type if isinstance(f.type, str) else f.type.__name__
    ok = {"bool": lambda: isinstance(v, bool), "int": lambda: isinstance(v, int) and not isinstance(v, bool),
          "float": lambda: isinstance(v, (int, float)) and not isinstance(v, bool),
          "tuple": lambda: isinstance(v, (tuple, list)), "str": lambda: isinstance(v, str)}[typ]
    if not ok():
        raise ConfigError(f"config key {f.name!r} expects {typ}, got {v!r}")
    return float(v) if typ == "float" else tuple(v) if typ == "tuple" else v




def make_config(preset: str = "cpu-tiny", overrides=(), loss_preset: str | None = None, values=None) -> Config:
    """Preset, then loss preset, then ``values`` (typed values by key, for code that sets keys itself), then the
    ``key=value`` overrides (a user's, which win), in that order; every value checked the same way."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; presets: {sorted(PRESETS)}")
    cfg = Config(preset=preset, **PRESETS[preset])
    if loss_preset is not None:
        if loss_preset not in LOSS_PRESETS:
            raise ConfigError(f"unknown loss preset {loss_preset!r}; loss presets: {sorted(LOSS_PRESETS)}")
        cfg = dataclasses.replace(cfg, **LOSS_PRESETS[loss_preset])
    by_name = {f.name: f for f in fields(Config)}
    changes, spelled = {}, {}
    for k, v in (values or {}).items():
        if k not in by_name:
            raise ConfigError(f"unknown config key {k!r}")
        changes[k] = _typed(by_name[k], v)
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


def _interval(text: str):
    """"[0, 1)" -> (lo, hi, lo included, hi included)."""
    lo, hi = (float(x) for x in text[1:-1].split(","))
    return lo, hi, text[0] == "[", text[-1] == "]"


def _problem(cfg: Config, f: dataclasses.Field) -> str | None:
    """What the value of key ``f`` must be, or None when it is fine (its bounds, then its check)."""
    m, v = f.metadata, getattr(cfg, f.name)
    if m["at_least"] is not None and v < m["at_least"]:
        return f"an integer >= {m['at_least']}" if f.type == "int" and m["at_least"] == 1 else f">= {m['at_least']}"
    if m["above"] is not None and not v > m["above"]:
        return f"> {m['above']}"
    if m["choices"] is not None and v not in m["choices"]:
        return " | ".join(m["choices"])
    if m["within"] is not None:
        lo, hi, lo_in, hi_in = _interval(m["within"])
        if not ((lo <= v if lo_in else lo < v) and (v <= hi if hi_in else v < hi)):
            return ("a fraction in " if f.name == "subset" else "in ") + m["within"]
    return m["check"](cfg) if m["check"] is not None else None


def validate(cfg: Config) -> None:
    """Every value's bounds and check, as declared beside its key (a bad value is a ConfigError naming the key,
    never a crash later)."""
    for f in fields(Config):
        want = _problem(cfg, f)
        if want is not None:
            raise ConfigError(f"config key {f.name!r} must be {want}, got {getattr(cfg, f.name)!r}")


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
    """The Config of a saved dict (``upgrade_dict`` first), every value checked as ``validate`` checks a new one (a
    checkpoint's config is someone else's file); a missing or unknown key is a ConfigError."""
    if not isinstance(d, dict) or not all(isinstance(k, str) for k in d):
        raise ConfigError(f"saved config: expected a JSON object of config keys, got {type(d).__name__}")
    d = upgrade_dict(d)
    by_name = {f.name for f in fields(Config)}
    unknown, missing = set(d) - by_name, by_name - set(d)
    if unknown or missing:
        raise ConfigError("not a config of this toolkit: " + ", ".join(
            x for x in (f"unknown keys {sorted(unknown)}" if unknown else "",
                        f"missing keys {sorted(missing)}" if missing else "") if x))
    cfg = Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
    for f in fields(Config):  # types first: a bound cannot be compared with a value of another type
        try:
            _typed(f, getattr(cfg, f.name))
        except ConfigError as e:
            raise ConfigError(f"saved config: {e}") from None
    try:
        validate(cfg)
    except ConfigError as e:
        raise ConfigError(f"saved config: {e}") from None
    except (TypeError, ValueError, IndexError) as e:  # a tuple whose items are not the key's (strings for sizes)
        raise ConfigError(f"saved config: a value of another type than its key's ({e})") from None
    return cfg


def save_config(cfg: Config, path) -> None:
    atomic_write_json(path, cfg.to_dict())
