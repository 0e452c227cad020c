"""Which scenes a split names, the one home of split logic for prep, the datasets, training and evaluation: the
devkit's splits (``nuscenes.utils.splits``), a dataroot's own ``<version>/splits.json``, and the default
(train split, val split) of a nuScenes version."""

from __future__ import annotations

import json
import logging
from contextlib import contextmanager
from pathlib import Path

from visionpad.shards.errors import SplitError
from visionpad.shards.index import read_index

# the devkit's (train split, val split) for each version it defines them for
SPLITS_OF_VERSION = {"v1.0-mini": ("mini_train", "mini_val"), "v1.0-trainval": ("train", "val")}
ALL_SCENES = "all"
HOLDOUT = "holdout"  # the train scenes a run holds out of training for checkpoint selection (config holdout_scenes)
_REGISTERED: dict = {}  # split name -> (scene names, the devkit split they are a part of)
logger = logging.getLogger(__name__)


@contextmanager
def registered_split(name: str, names, parent: str | None):
    """Within the block, ``name`` is a split of ``names`` (a part of the devkit split ``parent``): the datasets and
    evaluations resolve it like a devkit split (validation on a run's held-out train scenes)."""
    before = _REGISTERED.get(name)
    _REGISTERED[name] = (frozenset(names), parent)
    try:
        yield
    finally:
        if before is None:
            _REGISTERED.pop(name, None)
        else:
            _REGISTERED[name] = before


def registered_parent(name: str) -> str | None:
    """The devkit split a registered split is a part of (None: ``name`` is not registered)."""
    return _REGISTERED[name][1] if name in _REGISTERED else None


def resolve_split(split: str | None, dataroot: str | None = None, version: str | None = None,
                  recorded: dict | None = None) -> set[str] | None:
    """Scene names of ``split``: a devkit split (train, val, mini_train, ...), a name in the dataroot's own
    ``<version>/splits.json`` as the index recorded it (``recorded``) or as the dataroot holds it; None for no split
    or ``all`` (every scene: a dataset without splits, one scene per dataroot). SplitError naming the sources
    otherwise."""
    if split is None or split == ALL_SCENES:
        return None
    if split in _REGISTERED:
        return set(_REGISTERED[split][0])
    from nuscenes.utils.splits import create_splits_scenes

    custom = Path(dataroot) / version / "splits.json" if dataroot and version else None
    own = dict(recorded or {})
    if not own and custom is not None and custom.is_file():
        own = read_splits_file(custom)
    splits = create_splits_scenes(verbose=False)
    # the devkit's split names are nuScenes' scene lists: a dataroot of another version (Lyft's v1.01-train, an
    # in-house rig) that names its own "train" / "val" in splits.json means its own
    if version not in SPLITS_OF_VERSION and split in own:
        return set(own[split])
    if split in splits:
        return set(splits[split])
    if split in own:
        return set(own[split])
    raise SplitError(f"unknown split {split!r}: not a devkit split ({', '.join(sorted(splits))})"
                     + (f" nor in {custom}" if custom is not None else ""))


def read_splits_file(path: Path) -> dict:
    """``<version>/splits.json``: {split name: [scene names]}; SplitError naming the file otherwise. Opened by the
    dataroot files' rule (``safe_files``: inside the dataroot, a regular file, its size checked before it is read)."""
    from visionpad.safe_files import SourceFiles, UnsafeFile

    path = Path(path)
    try:
        raw = SourceFiles(path.parent.parent).read_bytes(path, "splits")
    except UnsafeFile as e:
        raise SplitError(str(e)) from None
    except OSError as e:
        raise SplitError(f"{path}: not a readable JSON object of split -> scene names ({e})") from None
    try:
        data = json.loads(raw.decode("utf-8"))
    except ValueError as e:
        raise SplitError(f"{path}: not a readable JSON object of split -> scene names ({e})") from None
    if not isinstance(data, dict) or not all(isinstance(v, list) and all(isinstance(n, str) for n in v)
                                             for v in data.values()):
        raise SplitError(f"{path}: expected a JSON object of split name -> list of scene names")
    return data


def index_split(idx, split: str | None) -> set[str] | None:
    """Scene names of ``split`` in the shards of index ``idx`` (:func:`resolve_split` of its dataroot; with several
    dataroots the union of each one's, a split that some of them lack taken from the others with one notice); None
    for every scene."""
    sources = idx.all_sources()
    if len(sources) == 1:
        s = sources[0]
        return resolve_split(split, s.local_dataroot(), s.version, s.splits)
    if split is None or split == ALL_SCENES:
        return None
    names, lacking, first = set(), [], None
    for s in sources:
        try:
            names |= resolve_split(split, s.local_dataroot(), s.version, s.splits) or set()
        except SplitError as e:
            lacking.append(s.version)
            first = first or e
    if len(lacking) == len(sources):
        raise first
    if lacking:
        logger.info("split %r: %d of the shards' %d dataroots do not define it (%s); it names the scenes of the "
                    "others", split, len(lacking), len(sources), ", ".join(lacking))
    return names


def default_splits(shards: str) -> tuple[str | None, str | None]:
    """(train split, val split) of the shards: the devkit's for its versions; for another version the ``train`` and
    ``val`` of the dataroot's splits.json as prep recorded it; (None, None) when there is no split information. With
    several dataroots, their common pair (None where they differ: a run then names its split)."""
    return _index_default_splits(read_index(shards))


def _index_default_splits(idx) -> tuple[str | None, str | None]:
    pairs = {_default_splits(s) for s in idx.all_sources()}
    if len(pairs) == 1:
        return next(iter(pairs))
    trains, vals = {p[0] for p in pairs}, {p[1] for p in pairs}
    return (trains.pop() if len(trains) == 1 else None), (vals.pop() if len(vals) == 1 else None)


def _default_splits(src) -> tuple[str | None, str | None]:
    if src.version in SPLITS_OF_VERSION:
        return SPLITS_OF_VERSION[src.version]
    own = src.splits or {}
    return ("train" if "train" in own else None), ("val" if "val" in own else None)


def resolve_train_split(name: str, shards: str) -> str | None:
    """The dataset ``split`` of a training run: ``name``; ``"all"`` -> every scene (None); ``""`` -> the train
    split of the shards (:func:`default_splits`), so that a plain run never trains on val scenes; SplitError when
    the shards have none (a version without split information needs an explicit choice)."""
    if name == ALL_SCENES:
        return None
    if name:
        return name
    idx = read_index(shards)
    src = idx.source
    train, val = _index_default_splits(idx)
    if train is None and len(idx.all_sources()) > 1:
        raise SplitError(f"train_split: the shards' dataroots ({', '.join(s.version for s in idx.all_sources())}) have "
                         "no common train split: set train_split=all to train on every scene, or name a split")
    if train is None:
        raise SplitError(f"train_split: the shards' version {src.version!r} has no train split (not a devkit "
                         "version, and its dataroot's splits.json, if any, names no \"train\"): set train_split=all "
                         "to train on every scene, or name a split")
    for s in idx.all_sources():
        own = s.splits or {}
        if s.version not in SPLITS_OF_VERSION and val is not None and train in own and val in own:
            both = set(own[train]) & set(own[val])
            if both:
                raise SplitError(f"train_split: splits.json's train and val share {len(both)} scene(s) (first "
                                 f"{sorted(both)[0]}): a run would train on val scenes")
    return train
