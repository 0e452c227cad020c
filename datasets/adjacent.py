"""``AdjacentFrameDataset``: multi-view current frames with per-camera adjacent frames.

Sample fields (V cameras in shard channel order, float32 unless noted):

* ``images [V,3,H,W]`` RGB in [0, 1]; ``K [V,3,3]`` (OpenCV pixel-centre convention);
  ``T_ego_cam [V,4,4]``, ``T_global_ego [V,4,4]`` (float64, each image's own ego pose);
  ``timestamp_us [V]`` int64; ``token`` (list of sample_data tokens); ``channel`` (list of the V camera names);
  ``scene`` (scene token);
  ``scene_name``; ``sample_token``.
* ``adjacent[offset]`` for every offset (default -1, +1) along each camera's own prev/next chain:
  the same fields plus ``dt_s [V]`` (adjacent minus current, seconds), ``T_camadj_cam [V,4,4]``
  (current camera frame -> adjacent camera frame, through each image's own ego pose),
  ``T_egoadj_ego [V,4,4]`` (current ego frame -> adjacent ego frame, per camera) and
  ``valid [V]`` bool.
* ``backbone_mask [V,1,H,W]`` (1 keep, 0 masked) when masking is on: for the backbone input only.
* ``fields``: each task's extras (``datasets.fields``): ``LidarPoints()`` (``lidar_points [M,5]`` lidar frame,
  ``T_ego_lidar``, ``T_global_ego_lidar``), ``Boxes()`` (``boxes`` in the reference ego frame: the current
  CAM_FRONT image's ego pose, as the model's volume), ``Occupancy()`` (Occ3D labels and ``T_ref_occ``; key
  frames without labels are left out), ``LidarDepth((W, H))`` (``lidar_depth [V,H,W]``, 0 = no point; zeros on
  a sweep anchor). Each field documents its entries. ``with_lidar``, ``with_boxes``, ``with_occupancy`` and
  ``lidar_depth_size=(W, H)`` are the earlier spelling of the first four (deprecated, one notice each).

``history=(h1, h2, ...)``: historical input frames, ``history[-h]`` with the same fields as ``adjacent[k]``, ``h``
camera sweeps back along each camera's own prev chain (the model's ``input_frames`` / ``input_frame_stride``).
Never across a scene start or a gap: where the chain ends first, the oldest frame it reached stands in (the
current frame when there is none before it) with ``valid`` False, and its ``dt_s`` / poses are those of the frame
that stands in, so the geometry stays exact; such samples are kept (history never drops a sample).

``decode_min_size=(W, H)``: each JPEG is decoded at the largest 1/2, 1/4 or 1/8 reduction that still covers
W x H (the model's input and render sizes) and its ``K`` scaled to match; None decodes every pixel.

``source``: a shard folder or a URI (``s3://bucket/prefix``); a remote source with ``cache_dir`` (default
``$VISIONPAD_SHARD_CACHE``) is downloaded once into it and read locally from then on (``ShardSource``).

``cameras``: the channel names read (default: every camera of the shards, in ``visionpad.conventions.camera_order``;
the first is the reference camera whose ego pose is the volume's frame); a name the shards lack is a ValueError.

``exclude_scenes``: scene names left out before the subset is drawn (a run's held-out train scenes,
``train.build.holdout_names``); part of the saved loader state's identity.

Missing neighbours (scene start/end, or a step longer than ``max_gap_us``, e.g. dropped frames; default
``sampling.auto_max_gap_us``: 200 ms, or 1.5 x the median key-frame gap in key-frame-only shards, where the adjacent
frames are the neighbouring key frames):
``missing='skip'`` drops the sample; ``missing='mask'`` keeps it with ``valid`` False and the
current frame in place of the neighbour (``dt_s`` 0, identity transforms). Pairs never cross scenes.

Undecodable images: ``on_bad_image='raise'`` raises an error naming the shard and token;
``'skip'`` drops the sample, logs it, counts it in ``bad_images`` and repeats the worker's previous
good sample at the end, so every rank still yields the same number of samples.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from visionpad.io_utils import atomic_write_json
from visionpad.shards.splits import index_split

from . import partition, sampling
from .augment import AugmentConfig, apply_augment
from .fields import Boxes, LidarDepth, LidarPoints, Occupancy, SampleField
from .frames import ImageDecodeError, finish_frame, read_frame, relative_frame
from .position import EpochPosition, ResumeMismatch  # noqa: F401 (ResumeMismatch: its import path)
from .source import ShardSource
from .subsets import select_scenes

logger = logging.getLogger(__name__)
DEFAULT_MAX_GAP_US = sampling.DEFAULT_MAX_GAP_US
MISSING = ("skip", "mask")
ON_BAD_IMAGE = ("skip", "raise")
# the earlier keyword spelling of the fields: name -> the field it asks for (value True, or the size)
DEPRECATED_FIELD_ARGS = {"with_lidar": lambda v: LidarPoints(), "with_boxes": lambda v: Boxes(),
                         "with_occupancy": lambda v: Occupancy(), "lidar_depth_size": lambda v: LidarDepth(tuple(v))}
_NOTICED: set = set()


def _fields_from_deprecated(kw: dict) -> list[SampleField]:
    unknown = set(kw) - set(DEPRECATED_FIELD_ARGS)
    if unknown:
        raise TypeError(f"AdjacentFrameDataset got unexpected keyword argument(s) {sorted(unknown)}")
    out = []
    for k, v in kw.items():
        if not v:
            continue
        if k not in _NOTICED:
            _NOTICED.add(k)
            logger.warning("AdjacentFrameDataset(%s=...) is deprecated: pass fields=(%s,) (visionpad.datasets.fields)",
                           k, type(DEPRECATED_FIELD_ARGS[k](v)).__name__ + ("(size)" if k == "lidar_depth_size" else "()"))
        out.append(DEPRECATED_FIELD_ARGS[k](v))
    return out


class AdjacentFrameDataset(EpochPosition, IterableDataset):
    def __init__(self, source: str, *, subset: float = 1.0, subset_seed: int = 0, seed: int = 0,
                 shuffle: bool = True, offsets=(-1, 1), augment: AugmentConfig | None = None,
                 split: str | None = None, scenes=None, anchor: str = "keyframes", missing: str = "skip",
                 max_gap_us: int | None = None, batch_size: int = 1, world_size: int | None = None,
                 rank: int | None = None, rank_mode: str = "pad", fields=(), verify: str = "sha256",
                 on_bad_image: str = "skip", decode_min_size: tuple[int, int] | None = None,
                 cache_dir: str | None = None, history=(), global_batch: int | None = None, exclude_scenes=(),
                 cameras=(), verify_at: str = "first-read", **deprecated):
        super().__init__()
        if missing not in MISSING:
            raise ValueError(f"missing must be 'skip' or 'mask', got {missing!r}")
        if on_bad_image not in ON_BAD_IMAGE:
            raise ValueError(f"on_bad_image must be 'skip' or 'raise', got {on_bad_image!r}")
        if anchor not in sampling.ANCHORS:
            raise ValueError(f"anchor must be 'keyframes' or 'sweeps', got {anchor!r}")
        if int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        if max_gap_us is not None and (int(max_gap_us) != max_gap_us or max_gap_us < 0):
            raise ValueError(f"max_gap_us must be an integer >= 0, got {max_gap_us!r}")
        if int(seed) != seed or seed < 0 or int(subset_seed) != subset_seed or subset_seed < 0:
            raise ValueError(f"seed and subset_seed must be integers >= 0, got {seed!r}, {subset_seed!r}")
        if any(int(o) != o for o in offsets):
            raise ValueError(f"offsets must be integers (camera sweeps), got {tuple(offsets)!r}")
        if world_size is not None and (int(world_size) != world_size or world_size < 1):
            raise ValueError(f"world_size must be an integer >= 1, got {world_size!r}")
        if rank is not None and world_size is not None and not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, world_size={world_size}), got {rank!r}")
        if any(int(h) != h or h < 1 for h in history):
            raise ValueError(f"history must be positive integers (camera sweeps back), got {tuple(history)!r}")
        self.fields = tuple(fields) + tuple(_fields_from_deprecated(deprecated))
        if any(not isinstance(f, SampleField) for f in self.fields):
            raise ValueError(f"fields must be visionpad.datasets.fields pieces, got {self.fields!r}")
        self.history = tuple(sorted(int(h) for h in history))
        self.exclude_scenes = tuple(sorted(exclude_scenes))  # scene names left out (a run's held-out scenes)
        self.cameras = tuple(cameras)                        # the cameras read (() = every camera of the shards)
        self.src = ShardSource(source, verify=verify, cache_dir=cache_dir, verify_at=verify_at)
        if max_gap_us is None:
            max_gap_us = sampling.auto_max_gap_us(self.src.meta)
        self.offsets = tuple(int(o) for o in offsets)
        if 0 in self.offsets:
            raise ValueError("offsets must be non-zero")
        self.subset, self.subset_seed, self.seed, self.shuffle = subset, subset_seed, seed, shuffle
        self.augment = augment
        self.missing, self.max_gap_us, self.anchor = missing, max_gap_us, anchor
        self.batch_size, self.rank_mode, self.on_bad_image = batch_size, rank_mode, on_bad_image
        self.decode_min_size = tuple(decode_min_size) if decode_min_size else None
        if world_size is None or rank is None:
            if torch.distributed.is_available() and torch.distributed.is_initialized():
                world_size, rank = torch.distributed.get_world_size(), torch.distributed.get_rank()
            else:
                world_size, rank = 1, 0
        self.world_size, self.rank = world_size, rank
        self.global_batch = int(global_batch or world_size * batch_size)
        if self.global_batch % (world_size * batch_size):
            raise ValueError(f"global batch {self.global_batch} is not a multiple of {world_size} rank(s) x batch size "
                             f"{batch_size}: no whole number of accumulation steps keeps it")
        self.per_rank = self.global_batch // world_size  # this rank's share of one optimizer step
        self._init_position()
        self._build(split, scenes)

    # ---------------------------------------------------------------- index
    def _build(self, split, scenes):
        m = self.src.meta
        self.channels = chans = sampling.select_cameras(sampling.channel_order(m.channel), self.cameras,
                                                        self.src.source)
        names = index_split(self.src.index, split)
        if scenes is not None:
            names = set(scenes) if names is None else names & set(scenes)
        scene_ok = np.ones(len(m.token), bool) if names is None else np.isin(m.scene_name, sorted(names))
        if self.exclude_scenes:
            scene_ok &= ~np.isin(m.scene_name, list(self.exclude_scenes))
        candidates = sorted(set(m.scene[scene_ok]))
        if not candidates:
            raise ValueError(f"no scene left in {self.src.source} after split={split!r} scenes={scenes!r}")
        self.scene_tokens = [str(t) for t in select_scenes(candidates, self.subset, self.subset_seed)]
        tok2scene_name = dict(zip(m.scene, m.scene_name))
        self.scene_names = [str(tok2scene_name[t]) for t in self.scene_tokens]
        logger.info("subset: %d of %d scenes (fraction %.3g, seed %d): %s", len(self.scene_tokens), len(candidates),
                    self.subset, self.subset_seed, ", ".join(sorted(self.scene_names)))
        self.prev_row, self.next_row = m.prev_row, m.next_row
        cur = sampling.current_frames(m, self.scene_tokens, chans, self.anchor, self.max_gap_us)
        adj = np.full((len(cur), len(self.offsets), len(chans)), -1, np.int64)
        for k, o in enumerate(self.offsets):
            adj[:, k] = self._walk(cur, o)[0]
        valid = adj >= 0
        self.field_info = {}
        for f in self.fields:
            keep, self.field_info[f.name] = f.select(self.src, cur)
            if keep is not None:
                cur, adj, valid = cur[keep], adj[keep], valid[keep]
        if self.missing == "skip":
            keep = valid.all((1, 2))
            cur, adj, valid = cur[keep], adj[keep], valid[keep]
        if not len(cur):
            why = (f"no adjacent sweep at offsets {self.offsets} within {self.max_gap_us} us for any "
                   f"{self.anchor[:-1]}" if self.offsets and self.missing == "skip" else "no complete camera set")
            raise ValueError(f"{self.src.source}: 0 samples from {len(self.scene_tokens)} scene(s) ({why}; "
                             f"missing='mask' keeps samples without neighbours)")
        self.cur_rows, self.adj_rows, self.adj_valid = cur, adj, valid
        # historical input frames: at a scene start (or a gap) the oldest frame reached stands in, marked invalid
        self.hist_rows = np.zeros((len(cur), len(self.history), len(chans)), np.int64)
        self.hist_valid = np.zeros((len(cur), len(self.history), len(chans)), bool)
        for k, h in enumerate(self.history):
            self.hist_rows[:, k], self.hist_valid[:, k] = self._walk(cur, -h, stand_in=True)
        self._kf_index = None
        logger.info("%d samples (%d cameras, offsets %s) from %d scenes", len(cur), len(chans), self.offsets,
                    len(self.scene_tokens))

    def _walk(self, cur: np.ndarray, o: int, stand_in: bool = False):
        links = self.next_row if o > 0 else self.prev_row
        return sampling.walk(self.src.meta, links, cur, o, self.max_gap_us, stand_in)

    @property
    def occ_class_counts(self):
        """Camera-visible voxels per Occ3D class over the samples (with the ``Occupancy`` field; else None)."""
        return self.field_info.get("occupancy", {}).get("class_counts")

    def __len__(self):
        """Samples this rank yields per epoch (equal on every rank)."""
        return partition.per_rank_count(len(self.cur_rows), self.world_size, self.rank_mode, self.per_rank)

    @property
    def reads_remotely(self) -> bool:
        return self.src.reads_remotely

    @property
    def num_samples(self) -> int:
        return len(self.cur_rows)

    # ---------------------------------------------------------------- state
    def identity(self) -> dict:
        """What a saved position is only valid for (the number of ranks is not part of it: the global order and the
        global batch are)."""
        return {"dataset": self.src.fingerprint, "scenes": list(self.scene_tokens), "subset": self.subset,
                "subset_seed": self.subset_seed, "seed": self.seed, "shuffle": self.shuffle,
                "offsets": list(self.offsets), "global_batch": self.global_batch, "batch_size": self.batch_size,
                "rank_mode": self.rank_mode, "missing": self.missing, "anchor": self.anchor,
                **({"history": list(self.history)} if self.history else {}),
                **({"exclude_scenes": list(self.exclude_scenes)} if self.exclude_scenes else {}),
                **({"cameras": list(self.channels)} if self.cameras else {})}

    def _state_extra(self) -> dict:
        return {"channels": list(self.channels)}

    def save_scene_list(self, path) -> None:
        atomic_write_json(path, {"subset": self.subset, "subset_seed": self.subset_seed,
                                 "scene_tokens": list(self.scene_tokens), "scene_names": list(self.scene_names)})

    def rank_order(self) -> np.ndarray:
        order = partition.epoch_order(len(self.cur_rows), self.seed, self.epoch, self.shuffle)
        return partition.rank_order(order, self.rank, self.world_size, self.rank_mode, self.per_rank)

    # ---------------------------------------------------------------- reading
    def _frame(self, rows):
        return read_frame(self.src, rows, self.decode_min_size)

    def _keyframe(self, sample_token):
        if self._kf_index is None:
            self._kf_index = {}
            for s in range(len(self.src.shards)):
                t = self.src.keyframe_table(s)
                for i, tok in enumerate(t.column("sample_token").to_pylist()):
                    self._kf_index[tok] = (s, i)
        s, i = self._kf_index[sample_token]
        return self.src.keyframe_table(s).slice(i, 1).to_pylist()[0]

    def build_sample(self, index: int, rng: np.random.Generator) -> dict:
        m = self.src.meta
        cur_rows = self.cur_rows[index]
        r0 = cur_rows[0]
        # every image of the sample asked for at once (a cold disk serves them together, not one fault at a time)
        self.src.will_need(np.unique(np.concatenate([cur_rows, self.adj_rows[index][self.adj_valid[index]],
                                                     self.hist_rows[index][self.hist_valid[index]]])))
        cur = self._frame(cur_rows)
        adj = {}
        for k, o in enumerate(self.offsets):
            valid = self.adj_valid[index, k]
            rows = np.where(valid, self.adj_rows[index, k], cur_rows)
            adj[o] = {**self._frame(rows), "valid": valid.copy()}
        hist = {}
        for k, h in enumerate(self.history):
            hist[-h] = {**self._frame(self.hist_rows[index, k]), "valid": self.hist_valid[index, k].copy()}
        kf = None
        if any(f.needs_keyframe for f in self.fields) and m.is_key_frame[r0]:
            kf = self._keyframe(str(m.sample[r0]))
        cur, adj, kf, mask = apply_augment(self.augment, cur, adj, kf, rng, hist)
        out = finish_frame(cur)
        out.update(scene=str(m.scene[r0]), scene_name=str(m.scene_name[r0]), sample_token=str(m.sample[r0]))
        out["adjacent"] = {o: relative_frame(a, cur) for o, a in adj.items()}
        if self.history:
            out["history"] = {o: relative_frame(a, cur) for o, a in hist.items()}
        if mask is not None:
            out["backbone_mask"] = torch.from_numpy(mask)
        where = f"shard {self.src.shard_name(int(m.shard[r0]))} sample {m.sample[r0]}"
        for f in self.fields:
            f.add(out, cur, kf, where)
        return out

    def __iter__(self):
        info = get_worker_info()
        count_here = self._note_worker(info)  # direct iteration in this process: count what is handed out
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        order = self.rank_order()
        positions = partition.worker_positions(len(order), self.consumed, wid, nw, self.batch_size)
        last, skipped = None, 0
        for p in positions:
            # keyed by the epoch position, so a sample is augmented alike on any number of ranks
            gp = partition.global_position(int(p), self.rank, self.world_size, self.per_rank)
            rng = np.random.default_rng([self.seed, self.epoch, gp])
            try:
                s = self.build_sample(int(order[p]), rng)
            except ImageDecodeError as e:
                if self.on_bad_image == "raise":
                    raise
                self.bad_images += 1
                skipped += 1
                logger.warning("skipping sample %d: %s", int(order[p]), e)
                continue
            last = s
            if count_here:
                self.consumed += 1
            yield s
        for _ in range(skipped if last is not None else 0):
            if count_here:
                self.consumed += 1
            yield last
        self._after_epoch(count_here)
