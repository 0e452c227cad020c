"""Which scenes a split names, the one home of split logic for prep, the datasets, training and evaluation: the
devkit's splits (``nuscenes.utils.splits``), a dataroot's own ``<version>/splits.json``, and the default
(train split, val split) of a nuScenes version."""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path

from visionpad.shards.errors import SplitError
from visionpad.shards.index import read_index

# the devkit's (train split, val split) for each version it defines them for
SPLITS_OF_VERSION = {"v1.0-mini": ("mini_train", "mini_val"), "v1.0-trainval": ("train", "val")}
ALL_SCENES = "all"
HOLDOUT = "holdout"  # the train scenes a run holds out of training for checkpoint selection (config holdout_scenes)
_REGISTERED: dict = {}  # split name -> (scene names, the devkit split they are a part of)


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
    (every scene). SplitError naming the sources otherwise."""
    if split is None:
        return None
    if split in _REGISTERED:
        return set(_REGISTERED[split][0])
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes(verbose=False)
    if split in splits:
        return set(splits[split])
    if recorded and split in recorded:
        return set(recorded[split])
    custom = Path(dataroot) / version / "splits.json" if dataroot and version else None
    if custom is not None and custom.exists():
        data = json.loads(custom.read_text())
        if split in data:
            return set(data[split])
    raise SplitError(f"unknown split {split!r}: not a devkit split ({', '.join(sorted(splits))})"
                     + (f" nor in {custom}" if custom is not None else ""))


def default_splits(shards: str) -> tuple[str | None, str | None]:
    """(train split, val split) of the devkit for the shards' version; (None, None) if it defines none."""
    return SPLITS_OF_VERSION.get(read_index(shards).source.version, (None, None))


def resolve_train_split(name: str, shards: str) -> str | None:
    """The dataset ``split`` of a training run: ``name``; ``"all"`` -> every scene (None); ``""`` -> the
    devkit's train split of the shards' version, so that a plain run never trains on val scenes."""
    if name == ALL_SCENES:
        return None
    return name or default_splits(shards)[0]
