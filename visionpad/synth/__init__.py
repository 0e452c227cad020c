"""A procedural driving world written in the exact nuScenes v1.0 layout (see :func:`generate`)."""

from visionpad.synth.reuse import world_matches
from visionpad.synth.writer import SynthOptions, generate

__all__ = ["SynthOptions", "generate", "world_matches"]
