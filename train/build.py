"""Where a Config is read into the plain settings of the shared modules, losses and datasets (nothing below the
recipes holds a Config): :func:`encoder_spec` (every task's encoder), :func:`pretrain_model`, :func:`loss_spec`, and
:func:`dataset` (the dataset of a training run, an evaluation, a render or a preview). A task's own head is built
in its folder (``tasks/<task>/``) from :func:`encoder_spec`."""

from __future__ import annotations

from visionpad.config import Config, ConfigError
from visionpad.losses.pretrain import PretrainLossSpec
from visionpad.model.encoder import EncoderSpec
from visionpad.model.visionpad import DecoderSpec, RenderSpec, VisionPAD, WarpSpec
from visionpad.model.volume_pad import FieldSpec, VolumePAD
from visionpad.safe_paths import redact
from visionpad.shards.index import read_index
from visionpad.shards.splits import HOLDOUT, index_split, registered_split, resolve_train_split

from ..datasets import AdjacentFrameDataset, AugmentConfig, LidarDepth
from ..datasets.mixture import MixtureDataset
from ..datasets.streams import StreamError, as_streams
from ..datasets.subsets import holdout_scenes

PURPOSES = ("train", "view", "evaluate")


def encoder_spec(cfg: Config) -> EncoderSpec:
    return EncoderSpec(tuple(cfg.backbone_depths), tuple(cfg.backbone_dims), cfg.feat_channels, cfg.feat_stride,
                       tuple(cfg.input_size), tuple(cfg.grid_min), tuple(cfg.grid_max), tuple(cfg.grid_dims),
                       cfg.voxel_channels, cfg.vt_convs, cfg.history_offsets(), cfg.backbone_drop_path)


def pretrain_model(cfg: Config) -> VisionPAD | VolumePAD:
    render = RenderSpec(tuple(cfg.render_size), cfg.near, cfg.far, cfg.tile_size, cfg.raster_backend)
    warp = WarpSpec(cfg.vel_hidden, cfg.warp_offset, cfg.vel_isolated, cfg.warp_per_camera) if cfg.use_velocity else None
    if cfg.decoder == "volume":
        field = FieldSpec(cfg.vr_rays, cfg.vr_samples, cfg.vr_importance, cfg.vr_channels, cfg.vr_sdf_hidden,
                          cfg.vr_sdf_blocks, cfg.vr_rgb_hidden, cfg.vr_rgb_blocks, cfg.vr_variance_init,
                          cfg.vr_lidar_ratio if cfg.w_lidar_depth > 0 else 0.0)
        return VolumePAD(encoder_spec(cfg), field, render, warp)
    decoder = DecoderSpec(cfg.gs_hidden, cfg.sh_degree, cfg.offset_scale, cfg.scale_min, cfg.scale_max,
                          cfg.opacity_filter, cfg.opacity_init_bias, cfg.gs_per_anchor, cfg.gs_mean,
                          cfg.gs_fixed_scale if cfg.gs_scale == "fixed" else None, cfg.gs_rotation == "fixed")
    return VisionPAD(encoder_spec(cfg), decoder, render, warp)


def loss_spec(cfg: Config) -> PretrainLossSpec:
    return PretrainLossSpec(w_img=cfg.w_img, w_vel=cfg.w_vel, w_pc=cfg.w_pc, w_smooth=cfg.w_smooth,
                            w_lidar_depth=cfg.w_lidar_depth, w_spatial=cfg.w_spatial,
                            w_vel_sparsity=cfg.w_vel_sparsity, use_photometric=cfg.use_photometric,
                            warp_offset=cfg.warp_offset, offsets=tuple(cfg.offsets), ssim_weight=cfg.ssim_weight,
                            pc_alpha_threshold=cfg.pc_alpha_threshold, near=cfg.near, far=cfg.far)


def pretrain_offsets(cfg: Config) -> tuple[int, ...]:
    """The adjacent frames pre-training reads: L_pc's offsets and the velocity warp's."""
    return tuple(sorted(set(cfg.offsets) | ({cfg.warp_offset} if cfg.use_velocity else set())))


def dataset(cfg: Config, shards: str, purpose: str, *, fields=(), split: str | None = None, rank: int = 0,
            world: int = 1, verify: str = "sha256", global_batch: int | None = None,
            scenes=None, streams=None) -> AdjacentFrameDataset | MixtureDataset:
    """The dataset of one purpose, with ``fields`` (the task's extras, ``datasets.fields``):

    * ``train``: the run's training scenes (``train_split``; the nested fraction ``subset`` of them), shuffled by
      ``seed``, augmented; pre-training reads key frames (or sweeps, ``anchor``) with their adjacent frames (and the
      LiDAR depth of C+L), a fine-tune its labelled key frames; consumed in global batches of ``global_batch``
      (default ``cfg.global_batch``, else ranks x ``batch_size``). With ``streams`` (``datasets.streams``: several
      shard folders, or one with a share of its own) a ``MixtureDataset`` of them; the run's held-out scenes are
      taken from the first stream, where validation reads;
    * ``view``: pre-training samples of ``split`` un-augmented and in order (previews of held-out frames);
    * ``evaluate``: every key frame of ``split`` in order, no adjacent frames.

    ``scenes`` (names) narrows ``view`` and ``evaluate`` to those scenes.
    """
    if purpose not in PURPOSES:
        raise ValueError(f"purpose must be one of {PURPOSES}, got {purpose!r}")
    common = dict(decode_min_size=cfg.decode_min_size(), history=cfg.history_offsets(), verify=verify,
                  max_gap_us=cfg.max_gap_us(), verify_at=cfg.verify_at)
    pretraining = cfg.task == "pretrain"
    fields = tuple(fields)
    if pretraining and cfg.w_lidar_depth > 0 and purpose != "evaluate":
        fields += (LidarDepth(tuple(cfg.render_size)),)
    if purpose == "evaluate":
        return AdjacentFrameDataset(shards, shuffle=False, offsets=(), split=split, scenes=scenes, fields=fields,
                                    cameras=cfg.camera_names(), **common)
    if purpose == "view":
        return AdjacentFrameDataset(shards, shuffle=False, offsets=pretrain_offsets(cfg), split=split, scenes=scenes,
                                    anchor=cfg.anchor, fields=fields, cameras=cfg.camera_names(), **common)
    if pretraining:
        aug = AugmentConfig(bev_rot_deg=cfg.bev_rot_deg, mask_ratio=cfg.mask_ratio, mask_patch=cfg.mask_patch)
        offsets, anchor = pretrain_offsets(cfg), cfg.anchor
    else:
        aug, offsets, anchor = AugmentConfig(bev_rot_deg=cfg.bev_rot_deg, bev_flip=cfg.bev_flip), (), "keyframes"
    train = dict(subset_seed=cfg.subset_seed, seed=cfg.seed, shuffle=True, offsets=offsets, augment=aug, anchor=anchor,
                 batch_size=cfg.batch_size, world_size=world, rank=rank, fields=fields,
                 global_batch=global_batch or cfg.global_batch or None, **common)
    specs = as_streams(streams if streams is not None else shards)

    def one(k, spec):   # a stream's own subset, split and cameras, else the run's; held-out scenes from the first
        return AdjacentFrameDataset(
            spec.source, subset=spec.subset if spec.subset is not None else cfg.subset,
            split=resolve_train_split(spec.split if spec.split is not None else cfg.train_split, spec.source),
            exclude_scenes=holdout_names(cfg, spec.source) if k == 0 else (),
            cameras=spec.cameras if spec.cameras is not None else cfg.camera_names(), **train)

    if len(specs) == 1 and specs[0].plain:
        return one(0, specs[0])
    parts = []
    for k, spec in enumerate(specs):
        try:
            parts.append(one(k, spec))
        except ValueError as e:  # which stream, for a run of several
            raise StreamError(f"stream {k + 1} ({redact(spec.source)}): {e}") from None
    return MixtureDataset(parts, specs)


def holdout_names(cfg: Config, shards: str) -> list[str]:
    """Scene names of the run's held-out train scenes (config ``holdout_scenes``; none when 0): left out of its
    training set, validated as split ``holdout`` (:func:`holdout_split`)."""
    if not cfg.holdout_scenes:
        return []
    idx = read_index(shards)
    split = resolve_train_split(cfg.train_split, shards)
    names = index_split(idx, split)
    by_token = {t: n for sh in idx.shards for t, n in zip(sh.scenes, sh.scene_names) if names is None or n in names}
    if cfg.holdout_scenes >= len(by_token):
        raise ConfigError(f"holdout_scenes={cfg.holdout_scenes} leaves no training scene: the train split of {redact(shards)} "
                          f"has {len(by_token)}")
    return sorted(by_token[t] for t in holdout_scenes(list(by_token), cfg.holdout_scenes))


def holdout_split(cfg: Config, shards: str):
    """The context in which split ``holdout`` names the run's held-out scenes (a part of its train split)."""
    return registered_split(HOLDOUT, holdout_names(cfg, shards), resolve_train_split(cfg.train_split, shards))
