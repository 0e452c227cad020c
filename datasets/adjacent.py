"""``AdjacentFrameDataset``: multi-view current frames with per-camera adjacent frames.

Sample fields (V cameras in shard channel order, float32 unless noted):

* ``images [V,3,H,W]`` RGB in [0, 1]; ``K [V,3,3]`` (OpenCV pixel-centre convention);
  ``T_ego_cam [V,4,4]``, ``T_global_ego [V,4,4]`` (float64, each image's own ego pose);
  ``timestamp_us [V]`` int64; ``token`` (list of sample_data tokens); ``scene`` (scene token);
  ``scene_name``; ``sample_token``.
* ``adjacent[offset]`` for every offset (default -1, +1) along each camera's own prev/next chain:
  the same fields plus ``dt_s [V]`` (adjacent minus current, seconds), ``T_camadj_cam [V,4,4]``
  (current camera frame -> adjacent camera frame, through each image's own ego pose),
  ``T_egoadj_ego [V,4,4]`` (current ego frame -> adjacent ego frame, per camera) and
  ``valid [V]`` bool.
* ``backbone_mask [V,1,H,W]`` (1 keep, 0 masked) when masking is on: for the backbone input only.
* with ``with_lidar``: ``lidar_points [M,5]`` (lidar frame), ``T_ego_lidar``, ``T_global_ego_lidar``;
  with ``with_boxes``: ``boxes`` dict in the reference ego frame (the current CAM_FRONT image's
  ego pose, as the model's volume): ``center [M,3]``, ``size_wlh [M,3]``, ``yaw [M]``,
  ``velocity [M,3]`` (NaN when the devkit has none), ``num_lidar_pts [M]``, ``category``,
  ``instance`` lists;
  with ``with_occupancy``: ``occupancy`` dict of the key frame's Occ3D labels, ``semantics [200,200,16]``
  uint8, ``mask_camera`` and ``mask_lidar`` bool (their own grid, in the LIDAR_TOP key frame's ego
  frame), and ``T_ref_occ [4,4]`` (float32) mapping that grid's frame into the reference ego frame
  (augmentation included: the labels move with the BEV rotation/flip); key frames without labels
  are left out.

``history=(h1, h2, ...)``: historical input frames, ``history[-h]`` with the same fields as ``adjacent[k]``, ``h``
camera sweeps back along each camera's own prev chain (the model's ``input_frames`` / ``input_frame_stride``).
Never across a scene start or a gap: where the chain ends first, the oldest frame it reached stands in (the
current frame when there is none before it) with ``valid`` False, and its ``dt_s`` / poses are those of the frame
that stands in, so the geometry stays exact; such samples are kept (history never drops a sample).

``lidar_depth_size=(W, H)``: ``lidar_depth [V,H,W]`` (float32, 0 = no point), the key frame's LIDAR_TOP points
projected into every camera at that size (``geometry.lidar``: each image through its own ego pose, nearest point
per pixel, 1-64 m), for the C+L pre-training term; all zeros on a sweep anchor (no LiDAR sweep at that time).

``decode_min_size=(W, H)``: each JPEG is decoded at the largest 1/2, 1/4 or 1/8 reduction that still covers
W x H (the model's input and render sizes) and its ``K`` scaled to match; None decodes every pixel.

``source``: a shard folder or a URI (``s3://bucket/prefix``); a remote source with ``cache_dir`` (default
``$VISIONPAD_SHARD_CACHE``) is downloaded once into it and read locally from then on (``ShardSource``).

Missing neighbours (scene start/end, or a step longer than ``max_gap_us``, e.g. dropped frames):
``missing='skip'`` drops the sample; ``missing='mask'`` keeps it with ``valid`` False and the
current frame in place of the neighbour (``dt_s`` 0, identity transforms). Pairs never cross scenes.

Undecodable images: ``on_bad_image='raise'`` raises an error naming the shard and token;
``'skip'`` drops the sample, logs it, counts it in ``bad_images`` and repeats the worker's previous
good sample at the end, so every rank still yields the same number of samples.
"""

from __future__ import annotations

import logging
import multiprocessing

import cv2
import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from visionpad.conventions import CAMERA_CHANNELS
from visionpad.datasets import partition
from visionpad.datasets.augment import AugmentConfig, apply_augment
from visionpad.datasets.shards import ShardSource
from visionpad.datasets.subsets import select_scenes
from visionpad.geometry.camera import scale_K
from visionpad.geometry.lidar import LIDAR_DEPTH_MAX_M, LIDAR_DEPTH_MIN_M, T_cam_lidar, lidar_depth_map
from visionpad.geometry.poses import invert_rigid_np
from visionpad.occupancy.labels import decode_labels
from visionpad.prep.index import resolve_split

logger = logging.getLogger(__name__)
DEFAULT_MAX_GAP_US = 200_000  # per chain step: 50/100 ms normally, 150 ms over one dropped frame
# Decoding a JPEG at 1/2, 1/4 or 1/8 of its size in the DCT domain (libjpeg's scaled IDCT, through OpenCV)
# skips most of the decode work when the model reads far fewer pixels than the file holds (a 1600x900 nuScenes
# image for a 160x90 input); the reduced image is ceil(w / f) x ceil(h / f).
JPEG_REDUCTIONS = (8, 4, 2, 1)
REDUCED_DECODE_FLAG = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                       8: cv2.IMREAD_REDUCED_COLOR_8}


class ResumeMismatch(ValueError):
    """A saved loader state that does not belong to this dataset configuration."""


class ImageDecodeError(RuntimeError):
    pass


class AdjacentFrameDataset(IterableDataset):
    def __init__(self, source: str, *, subset: float = 1.0, subset_seed: int = 0, seed: int = 0,
                 shuffle: bool = True, offsets=(-1, 1), augment: AugmentConfig | None = None,
                 split: str | None = None, scenes=None, anchor: str = "keyframes", missing: str = "skip",
                 max_gap_us: int = DEFAULT_MAX_GAP_US, batch_size: int = 1, world_size: int | None = None,
                 rank: int | None = None, rank_mode: str = "pad", with_lidar: bool = False,
                 with_boxes: bool = False, with_occupancy: bool = False, verify: str = "sha256",
                 on_bad_image: str = "skip", decode_min_size: tuple[int, int] | None = None,
                 cache_dir: str | None = None, lidar_depth_size: tuple[int, int] | None = None, history=()):
        super().__init__()
        if missing not in ("skip", "mask"):
            raise ValueError(f"missing must be 'skip' or 'mask', got {missing!r}")
        if on_bad_image not in ("skip", "raise"):
            raise ValueError(f"on_bad_image must be 'skip' or 'raise', got {on_bad_image!r}")
        if anchor not in ("keyframes", "sweeps"):
            raise ValueError(f"anchor must be 'keyframes' or 'sweeps', got {anchor!r}")
        if int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        if int(max_gap_us) != max_gap_us or max_gap_us < 0:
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
        self.history = tuple(sorted(int(h) for h in history))
        self.src = ShardSource(source, verify=verify, cache_dir=cache_dir)
        self.offsets = tuple(int(o) for o in offsets)
        if 0 in self.offsets:
            raise ValueError("offsets must be non-zero")
        self.subset, self.subset_seed, self.seed, self.shuffle = subset, subset_seed, seed, shuffle
        self.augment = augment
        self.missing, self.max_gap_us, self.anchor = missing, max_gap_us, anchor
        self.batch_size, self.rank_mode = batch_size, rank_mode
        self.with_lidar, self.with_boxes, self.on_bad_image = with_lidar, with_boxes, on_bad_image
        self.with_occupancy = with_occupancy
        self.lidar_depth_size = tuple(lidar_depth_size) if lidar_depth_size else None
        self.decode_min_size = tuple(decode_min_size) if decode_min_size else None
        if world_size is None or rank is None:
            if torch.distributed.is_available() and torch.distributed.is_initialized():
                world_size, rank = torch.distributed.get_world_size(), torch.distributed.get_rank()
            else:
                world_size, rank = 1, 0
        self.world_size, self.rank = world_size, rank
        self.epoch, self.consumed, self.bad_images = 0, 0, 0
        self._driven = False                              # StreamingLoader counts consumption itself
        self._worker_flag = multiprocessing.RawValue("b", 0)  # set by a worker of a plain DataLoader
        self._build(split, scenes)

    # ---------------------------------------------------------------- index
    def _build(self, split, scenes):
        m = self.src.meta
        chans = [c for c in CAMERA_CHANNELS if c in set(m.channel)] + sorted(set(m.channel) - set(CAMERA_CHANNELS))
        self.channels = chans
        src = self.src.index.get("source", {})
        names = resolve_split(split, src.get("dataroot"), src.get("version"))
        if scenes is not None:
            names = set(scenes) if names is None else names & set(scenes)
        scene_ok = np.ones(len(m.token), bool) if names is None else np.isin(m.scene_name, sorted(names))
        candidates = sorted(set(m.scene[scene_ok]))
        if not candidates:
            raise ValueError(f"no scene left in {self.src.source} after split={split!r} scenes={scenes!r}")
        self.scene_tokens = select_scenes(candidates, self.subset, self.subset_seed)
        tok2scene_name = dict(zip(m.scene, m.scene_name))
        self.scene_names = [tok2scene_name[t] for t in self.scene_tokens]
        logger.info("subset %.3g of %d scenes (seed %d): %s", self.subset, len(candidates), self.subset_seed,
                    ", ".join(sorted(self.scene_names)))
        row_of = {t: i for i, t in enumerate(m.token)}
        self.prev_row = np.array([row_of.get(t, -1) if t else -1 for t in m.prev], np.int64)
        self.next_row = np.array([row_of.get(t, -1) if t else -1 for t in m.next], np.int64)
        keep_scene = np.isin(m.scene, self.scene_tokens)
        ch_idx = {c: i for i, c in enumerate(chans)}
        V = len(chans)
        groups = {}
        if self.anchor == "keyframes":
            for r in np.nonzero(keep_scene & m.is_key_frame)[0]:
                groups.setdefault(m.sample[r], [-1] * V)[ch_idx[m.channel[r]]] = r
        else:  # every frame of the reference camera, other cameras by nearest timestamp
            for sc in self.scene_tokens:
                rows = np.nonzero(m.scene == sc)[0]
                by_ch = {c: rows[m.channel[rows] == c] for c in chans}
                for r in by_ch[chans[0]]:
                    g = [r]
                    for c in chans[1:]:
                        cand = by_ch[c]
                        j = cand[np.argmin(np.abs(m.timestamp_us[cand] - m.timestamp_us[r]))] if len(cand) else -1
                        g.append(j if j >= 0 and abs(m.timestamp_us[j] - m.timestamp_us[r]) <= self.max_gap_us else -1)
                    groups[m.token[r]] = g
        cur = np.array([g for g in groups.values() if min(g) >= 0], np.int64).reshape(-1, V)
        order = np.lexsort((m.timestamp_us[cur[:, 0]], m.scene_name[cur[:, 0]])) if len(cur) else np.zeros(0, int)
        cur = cur[order]
        adj = np.full((len(cur), len(self.offsets), V), -1, np.int64)
        for k, o in enumerate(self.offsets):
            adj[:, k] = self._walk(cur, o)[0]
        valid = adj >= 0
        self.occ_class_counts = None
        if self.with_occupancy:
            counts = self._labelled_keyframes()
            has = np.array([str(m.sample[r]) in counts and bool(m.is_key_frame[r]) for r in cur[:, 0]], bool)
            if not has.all():
                logger.info("with_occupancy: %d of %d samples have no Occ3D labels and are left out",
                            int((~has).sum()), len(has))
            cur, adj, valid = cur[has], adj[has], valid[has]
            if not len(cur):
                raise ValueError(f"{self.src.source}: no key frame with Occ3D labels among the selected scenes "
                                 "(were the shards prepared with --occ-root?)")
            self.occ_class_counts = np.sum([counts[str(m.sample[r])] for r in cur[:, 0]], axis=0)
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
        self.hist_rows = np.zeros((len(cur), len(self.history), V), np.int64)
        self.hist_valid = np.zeros((len(cur), len(self.history), V), bool)
        for k, h in enumerate(self.history):
            self.hist_rows[:, k], self.hist_valid[:, k] = self._walk(cur, -h, stand_in=True)
        self._kf_index = None
        logger.info("%d samples (%d cameras, offsets %s) from %d scenes", len(cur), V, self.offsets, len(self.scene_tokens))

    def _walk(self, cur: np.ndarray, o: int, stand_in: bool = False):
        """(rows, reached) ``o`` steps along each camera's next (o > 0) or prev chain from rows ``cur``, never
        across a scene or a gap longer than ``max_gap_us``. Rows not reached are -1, or with ``stand_in`` the last
        row the walk reached (the oldest available frame; ``cur`` itself when not one step exists)."""
        m = self.src.meta
        r = cur.copy()
        ok = np.ones_like(r, bool)
        step_arr = self.next_row if o > 0 else self.prev_row
        for _ in range(abs(o)):
            nr = np.where(ok, step_arr[np.maximum(r, 0)], -1)
            ok &= nr >= 0
            gap = np.abs(m.timestamp_us[np.maximum(nr, 0)] - m.timestamp_us[np.maximum(r, 0)])
            ok &= gap <= self.max_gap_us
            ok &= m.scene[np.maximum(nr, 0)] == m.scene[np.maximum(r, 0)]
            r = np.where(ok, nr, r if stand_in else -1)
        return r, ok

    def _labelled_keyframes(self) -> dict:
        """{sample_token: class counts [18]} of the key frames whose row holds Occ3D labels."""
        import pyarrow.compute as pc

        out = {}
        for s in range(len(self.src.shards)):
            t = self.src.keyframe_table(s)
            n = pc.binary_length(t.column("occ_labels")).to_numpy(zero_copy_only=False)
            for tok, k, c in zip(t.column("sample_token").to_pylist(), n, t.column("occ_class_counts").to_pylist()):
                if k > 0:
                    out[tok] = np.asarray(c, np.int64)
        self.src.drop_handles()  # reopened lazily per worker
        return out

    def __len__(self):
        """Samples this rank yields per epoch (equal on every rank)."""
        return partition.per_rank_count(len(self.cur_rows), self.world_size, self.rank_mode)

    @property
    def num_samples(self) -> int:
        return len(self.cur_rows)

    # ---------------------------------------------------------------- state
    def identity(self) -> dict:
        return {"dataset": self.src.fingerprint, "scenes": list(self.scene_tokens), "subset": self.subset,
                "subset_seed": self.subset_seed, "seed": self.seed, "shuffle": self.shuffle,
                "offsets": list(self.offsets), "world_size": self.world_size, "batch_size": self.batch_size,
                "rank_mode": self.rank_mode, "missing": self.missing, "anchor": self.anchor,
                **({"history": list(self.history)} if self.history else {})}

    def state_dict(self) -> dict:
        """The position to resume from: exact after iterating this dataset directly or through
        ``StreamingLoader``; refused after a plain DataLoader's worker processes iterated it (their progress is
        invisible here)."""
        if self._worker_flag.value and not self._driven:
            raise RuntimeError("state_dict(): DataLoader worker processes iterated this dataset, so this process "
                               "cannot know how far; use visionpad.datasets.StreamingLoader (exact resume with "
                               "workers) or iterate the dataset in this process")
        return {**self.identity(), "epoch": self.epoch, "samples_consumed": self.consumed}

    def load_state_dict(self, state: dict) -> None:
        mine = self.identity()
        diff = [k for k in mine if state.get(k) != mine[k]]
        if diff:
            what = ", ".join(f"{k}: saved {state.get(k)!r:.60} vs now {mine[k]!r:.60}" for k in diff)
            raise ResumeMismatch(f"cannot resume: the saved loader state belongs to another configuration ({what})")
        consumed = int(state["samples_consumed"])
        if not 0 <= consumed <= len(self):
            raise ResumeMismatch(f"cannot resume: the saved loader state has consumed {consumed} samples of an epoch "
                                 f"of {len(self)} on this rank")
        self.epoch, self.consumed = int(state["epoch"]), consumed

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.consumed = epoch, 0

    def save_scene_list(self, path) -> None:
        from visionpad.io_utils import atomic_write_json

        atomic_write_json(path, {"subset": self.subset, "subset_seed": self.subset_seed,
                                 "scene_tokens": list(self.scene_tokens), "scene_names": list(self.scene_names)})

    def rank_order(self) -> np.ndarray:
        order = partition.epoch_order(len(self.cur_rows), self.seed, self.epoch, self.shuffle)
        return partition.rank_order(order, self.rank, self.world_size, self.rank_mode)

    # ---------------------------------------------------------------- reading
    def reduction(self, r: int) -> int:
        """The JPEG decode reduction of image row ``r``: the largest of 1, 2, 4, 8 whose reduced image still covers
        ``decode_min_size`` (1 without one)."""
        if self.decode_min_size is None:
            return 1
        m, (W, H) = self.src.meta, self.decode_min_size
        w, h = int(m.width[r]), int(m.height[r])
        return next(f for f in JPEG_REDUCTIONS if f == 1 or (-(-w // f) >= W and -(-h // f) >= H))

    def _decode(self, r: int) -> np.ndarray:  # BGR
        m = self.src.meta
        img = cv2.imdecode(self.src.jpeg(int(m.shard[r]), int(m.row[r])), REDUCED_DECODE_FLAG[self.reduction(r)])
        if img is None:
            raise ImageDecodeError(f"undecodable image {m.token[r]} in shard {self.src.shard_name(int(m.shard[r]))}")
        return img

    def _images(self, rows):
        """RGB uint8 [V, H, W, 3]: the BGR->RGB conversion writes straight into the stacked array (no
        separate stacking copy); a list when the cameras differ in size."""
        imgs = [self._decode(r) for r in rows]
        if any(i.shape != imgs[0].shape for i in imgs):
            return [cv2.cvtColor(i, cv2.COLOR_BGR2RGB) for i in imgs]
        out = np.empty((len(imgs),) + imgs[0].shape, np.uint8)
        for v, i in enumerate(imgs):
            cv2.cvtColor(i, cv2.COLOR_BGR2RGB, dst=out[v])
        return out

    def _frame(self, rows):
        m = self.src.meta
        K = m.K[rows].copy()
        for v, r in enumerate(rows):
            f = self.reduction(r)
            if f > 1:  # libjpeg's scaled IDCT averages f x f blocks: the pixel-area resize of scale_K
                K[v] = scale_K(K[v], 1.0 / f, 1.0 / f)
        return {"images": self._images(rows), "K": K, "T_ego_cam": m.T_ego_cam[rows].copy(),
                "T_global_ego": m.T_global_ego[rows].copy(), "timestamp_us": m.timestamp_us[rows].copy(),
                "token": [str(t) for t in m.token[rows]]}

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
        wants_kf = self.with_lidar or self.with_boxes or self.with_occupancy or self.lidar_depth_size
        if wants_kf and m.is_key_frame[cur_rows[0]]:
            kf = self._keyframe(str(m.sample[cur_rows[0]]))
        cur, adj, kf, mask = apply_augment(self.augment, cur, adj, kf, rng, hist)
        out = _finish_frame(cur)
        out.update(scene=str(m.scene[cur_rows[0]]), scene_name=str(m.scene_name[cur_rows[0]]),
                   sample_token=str(m.sample[cur_rows[0]]))
        out["adjacent"] = {o: _relative_frame(a, cur) for o, a in adj.items()}
        if self.history:
            out["history"] = {o: _relative_frame(a, cur) for o, a in hist.items()}
        if mask is not None:
            out["backbone_mask"] = torch.from_numpy(mask)
        if self.lidar_depth_size is not None:
            out["lidar_depth"] = torch.from_numpy(_lidar_depth(cur, kf, self.lidar_depth_size))
        if kf is not None:
            if self.with_lidar:
                out["lidar_points"] = torch.from_numpy(np.frombuffer(kf["points"], np.float32).reshape(-1, 5).copy())
                out["T_ego_lidar"] = torch.from_numpy(kf["T_ego_lidar"].astype(np.float32))
                out["T_global_ego_lidar"] = torch.from_numpy(kf["T_global_ego_lidar"])
            if self.with_boxes:
                out["boxes"] = kf["boxes_ego"]
            if self.with_occupancy:
                lab = decode_labels(kf["occ_labels"], f"shard {self.src.shard_name(int(m.shard[cur_rows[0]]))} "
                                                      f"sample {m.sample[cur_rows[0]]} occ_labels")
                out["occupancy"] = {"semantics": torch.from_numpy(lab.semantics),
                                    "mask_camera": torch.from_numpy(lab.mask_camera),
                                    "mask_lidar": torch.from_numpy(lab.mask_lidar)}
                # the labels' grid lives in the un-augmented LIDAR_TOP ego frame; the reference frame is augmented
                T_global_occ = np.asarray(kf["lidar_T_global_ego"]).reshape(4, 4)
                out["T_ref_occ"] = torch.from_numpy(
                    (invert_rigid_np(cur["T_global_ego"][0]) @ T_global_occ).astype(np.float32))
        return out

    def __iter__(self):
        info = get_worker_info()
        if info is not None and not self._driven:
            self._worker_flag.value = 1  # the parent cannot see this worker's progress: its state_dict() refuses
        count_here = info is None and not self._driven  # direct iteration in this process: count what is handed out
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        order = self.rank_order()
        positions = partition.worker_positions(len(order), self.consumed, wid, nw, self.batch_size)
        last, skipped = None, 0
        for p in positions:
            rng = np.random.default_rng([self.seed, self.epoch, int(p) * self.world_size + self.rank])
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
        if count_here:  # a whole epoch handed out: the next iteration starts the next one (as StreamingLoader)
            self.set_epoch(self.epoch + 1)

    def __getstate__(self):
        d = dict(self.__dict__)
        # shared with worker processes while they are being started (fork or spawn); a plain copy gets its own
        if multiprocessing.context.get_spawning_popen() is None:
            d["_worker_flag"] = None
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        if self._worker_flag is None:
            self._worker_flag = multiprocessing.RawValue("b", 0)


def _relative_frame(a: dict, cur: dict) -> dict:
    """An adjacent or historical frame's fields plus its relation to the current frame, per camera."""
    f = _finish_frame(a)
    Tg_c = cur["T_global_ego"] @ cur["T_ego_cam"]
    Tg_a = a["T_global_ego"] @ a["T_ego_cam"]
    f["T_camadj_cam"] = torch.from_numpy((invert_rigid_np(Tg_a) @ Tg_c).astype(np.float32))
    f["T_egoadj_ego"] = torch.from_numpy((invert_rigid_np(a["T_global_ego"]) @ cur["T_global_ego"]).astype(np.float32))
    f["dt_s"] = torch.from_numpy(((a["timestamp_us"] - cur["timestamp_us"]) / 1e6).astype(np.float32))
    f["valid"] = torch.from_numpy(a["valid"])
    return f


def _lidar_depth(cur: dict, kf: dict | None, size) -> np.ndarray:
    """[V, H, W] float32 LiDAR z-depth of each camera at ``size`` = (W, H) (0 = no point; all 0 without a key
    frame): the key frame's LIDAR_TOP points through each image's own ego pose, within the supervision window."""
    W, H = size
    imgs = cur["images"]
    d = np.zeros((len(imgs), H, W), np.float32)
    if kf is None:
        return d
    pts = np.frombuffer(kf["points"], np.float32).reshape(-1, 5)
    Tgl, Tel = np.asarray(kf["T_global_ego_lidar"], np.float64), np.asarray(kf["T_ego_lidar"], np.float64)
    for v, img in enumerate(imgs):
        h0, w0 = img.shape[:2]
        K = scale_K(cur["K"][v], W / w0, H / h0)  # as the model resizes its render targets (resize_images)
        T = T_cam_lidar(cur["T_global_ego"][v], cur["T_ego_cam"][v], Tgl, Tel)
        d[v] = lidar_depth_map(pts, T, K, W, H, LIDAR_DEPTH_MIN_M, LIDAR_DEPTH_MAX_M)
    return d


def _finish_frame(f: dict) -> dict:
    # one conversion pass; the result is a [V,3,H,W] view of HWC memory (collate makes it contiguous)
    x = f["images"] if isinstance(f["images"], np.ndarray) else np.stack(f["images"])
    # numpy, single-threaded: torch's intra-op pool made this 10x slower on a loaded 2-core machine
    x = x.astype(np.float32)
    x *= np.float32(1.0 / 255.0)
    imgs = torch.from_numpy(x).permute(0, 3, 1, 2)
    return {"images": imgs,
            "K": torch.from_numpy(f["K"].astype(np.float32)),
            "T_ego_cam": torch.from_numpy(f["T_ego_cam"].astype(np.float32)),
            "T_global_ego": torch.from_numpy(f["T_global_ego"]),
            "timestamp_us": torch.from_numpy(f["timestamp_us"].astype(np.int64)),
            "token": f["token"]}
