"""What the rasterizer returns (:class:`RenderOutput` with its :class:`RenderCounts`) and what its stages hand
each other (:class:`Projected`, :class:`Tiles`): shared by every backend."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch


@dataclass
class RenderCounts:
    """What one call did (for benchmarks): Gaussians that could be visible, pairs in front of a camera and
    on screen, (pair, tile) intersections, Gaussian-pixel evaluations (padding included; 0 where a backend does
    not report it)."""

    gaussians_kept: int = 0
    visible_pairs: int = 0
    tile_intersections: int = 0
    evaluated_pairs: int = 0


class RenderOutput(tuple):
    """(color [..., V, H, W, D], depth [..., V, H, W, 1] accumulated camera-z depth sum_i w_i z_i, alpha
    [..., V, H, W, 1] = 1 - final transmittance), unpackable as three; ``counts`` (RenderCounts) rides along."""

    def __new__(cls, color, depth, alpha, counts: RenderCounts | None = None):
        self = super().__new__(cls, (color, depth, alpha))
        self.counts = counts
        return self

    color = property(lambda self: self[0])
    depth = property(lambda self: self[1])
    alpha = property(lambda self: self[2])


class Projected(NamedTuple):
    """Stage 1's pairs (camera v of scene b, Gaussian), M of them: indices, 2D means [M,2], 2D covariances
    [M,2,2], conics [M,3], opacities [M], features [M,D+1] (colour, then camera z)."""

    b: torch.Tensor
    v: torch.Tensor
    m2d: torch.Tensor
    cov2d: torch.Tensor
    conic: torch.Tensor
    opac: torch.Tensor
    feat: torch.Tensor
    gaussians_kept: int


class Tiles(NamedTuple):
    """Stage 2's lists: ``pairs`` (indices into Projected) sorted by tile id then depth; per active tile
    (``active`` ids over B x V x tiles_y x tiles_x) its list ``counts`` and ``starts`` into ``pairs``."""

    pairs: torch.Tensor
    active: torch.Tensor
    counts: torch.Tensor
    starts: torch.Tensor
    tiles_x: int
    tiles_y: int
    visible_pairs: int
