"""Fixed, nested data subsets chosen by scene: a pure function of (seed, scene token)."""

from __future__ import annotations

import hashlib
import math


def scene_rank_key(seed, scene_token: str) -> str:
    return hashlib.sha256(f"{seed}:{scene_token}".encode()).hexdigest()


def select_scenes(scene_tokens, fraction: float, seed: int = 0) -> list[str]:
    """The first ceil(fraction * N) scenes in sha256(seed:token) order.

    Independent of shard layout, machine and input order; nested across fractions for one seed
    (10 % is a prefix of 25 %, ...). At least one scene for any fraction > 0.
    """
    if not 0 < fraction <= 1:
        raise ValueError(f"subset fraction must be in (0, 1], got {fraction}")
    uniq = sorted(set(scene_tokens), key=lambda t: scene_rank_key(seed, t))
    return uniq[: max(1, math.ceil(fraction * len(uniq) - 1e-9))]


HOLDOUT_SEED = "holdout"  # the order of held-out scenes: its own, so no subset seed ever selects them first


def holdout_scenes(scene_tokens, n: int) -> list[str]:
    """The ``n`` scenes last in sha256("holdout":token) order: held out of training for checkpoint selection, the same
    for every subset fraction and seed (training draws its subset from the others)."""
    uniq = sorted(set(scene_tokens), key=lambda t: scene_rank_key(HOLDOUT_SEED, t))
    return uniq[len(uniq) - n:] if n > 0 else []
