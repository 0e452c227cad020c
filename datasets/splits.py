"""Which scenes train and which evaluate: the devkit's splits for the shards' nuScenes version."""

from __future__ import annotations

# the devkit's (train split, val split) for each version it defines them for
SPLITS_OF_VERSION = {"v1.0-mini": ("mini_train", "mini_val"), "v1.0-trainval": ("train", "val")}
ALL_SCENES = "all"


def default_splits(shards: str) -> tuple[str | None, str | None]:
    """(train split, val split) of the devkit for the shards' version; (None, None) if it defines none."""
    from visionpad.prep.index import read_index

    version = read_index(shards)["source"].get("version", "")
    return SPLITS_OF_VERSION.get(version, (None, None))


def resolve_train_split(name: str, shards: str) -> str | None:
    """The dataset ``split`` of a training run: ``name``; ``"all"`` -> every scene (None); ``""`` -> the
    devkit's train split of the shards' version, so that a plain run never trains on val scenes."""
    if name == ALL_SCENES:
        return None
    return name or default_splits(shards)[0]


def trained_scenes_scored(checkpoint, scene_names) -> list[str]:
    """The scenes among ``scene_names`` that the run of ``checkpoint`` (RUN/checkpoints/x.pt, with
    RUN/scenes.json) trained on; logged as a warning: their scores measure memory, not generalisation."""
    import json
    import logging
    from pathlib import Path

    path = Path(checkpoint).resolve().parent.parent / "scenes.json"
    if not path.exists():
        return []
    try:
        trained = set(json.loads(path.read_text())["scene_names"])
    except (ValueError, KeyError):
        return []
    leak = sorted(trained & set(scene_names))
    if leak:
        logging.getLogger(__name__).warning(
            "%d evaluated scene(s) were training scenes of %s (%s): these scores are not held-out", len(leak),
            path.parent, ", ".join(leak[:5]) + (" ..." if len(leak) > 5 else ""))
    return leak
