"""Whether a folder already holds the world that a set of options generates (so that it can be reused)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from visionpad.synth import gt as synth_gt
from visionpad.synth.writer import WORLD_VERSION, SynthOptions


def world_matches(root: Path, opt: SynthOptions) -> bool:
    """True when ``root`` holds the world of ``opt`` written by this toolkit's world version."""
    readme = synth_gt.readme_path(root)
    if not readme.exists():
        return False
    saved_readme = json.loads(readme.read_text())
    if saved_readme.get("world_version", 1) != WORLD_VERSION:  # the same options make another world now
        return False
    # an option added to SynthOptions after a world was written is absent from its README: its default (which
    # reproduces what the earlier toolkit wrote) stands in
    saved = {**json.loads(json.dumps(asdict(SynthOptions(out="")))), **saved_readme["options"]}
    mine = json.loads(json.dumps(asdict(opt)))
    same = lambda d: {k: v for k, v in d.items() if k not in ("workers", "out")}  # neither changes the world
    return same(saved) == same(mine)
