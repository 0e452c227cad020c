"""The BEV canvas masks live on, in the reference ego frame (x forward, y left; see conventions.py).

A canvas is indexed ``[X, Y]`` like the voxel grid: cell (i, j) has its centre at
``(x_min + (i + 0.5) * cell, y_min + (j + 0.5) * cell)``. Named canvases: ``bevfusion`` (BEVFusion's map
segmentation: [-50, 50] m at 0.5 m, 200 x 200) and ``uniad`` (UniAD's: 200 x 200 over 102.4 m, 0.512 m cells);
``HALF:CELL`` (e.g. ``25:0.25``) is a square canvas of half-size HALF metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Canvas:
    x_min: float
    x_max: float
    y_min: float
    y_max: float
    cell: float

    @property
    def dims(self) -> tuple[int, int]:
        return (int(round((self.x_max - self.x_min) / self.cell)), int(round((self.y_max - self.y_min) / self.cell)))

    def centres(self) -> np.ndarray:  # [X, Y, 2] cell centres, metres
        X, Y = self.dims
        x = self.x_min + (np.arange(X) + 0.5) * self.cell
        y = self.y_min + (np.arange(Y) + 0.5) * self.cell
        return np.stack(np.meshgrid(x, y, indexing="ij"), -1)

    def to_cells(self, xy: np.ndarray) -> np.ndarray:  # [..., 2] metres -> [..., 2] continuous (i, j), centre = integer
        return np.stack([(xy[..., 0] - self.x_min) / self.cell - 0.5, (xy[..., 1] - self.y_min) / self.cell - 0.5], -1)

    def inside(self, grid_min, grid_max) -> np.ndarray:
        """bool [X, Y]: cells whose centre lies inside the xy extent of a voxel grid (its upper faces exclusive)."""
        c = self.centres()
        return ((c[..., 0] >= grid_min[0]) & (c[..., 0] < grid_max[0]) & (c[..., 1] >= grid_min[1])
                & (c[..., 1] < grid_max[1]))

    @property
    def reach_m(self) -> float:
        """Distance from the frame's origin to the canvas's farthest corner (a stored patch must reach it)."""
        return float(np.hypot(max(abs(self.x_min), abs(self.x_max)), max(abs(self.y_min), abs(self.y_max))))


CANVASES = {"bevfusion": Canvas(-50.0, 50.0, -50.0, 50.0, 0.5), "uniad": Canvas(-51.2, 51.2, -51.2, 51.2, 0.512)}


def parse_canvas(text: str) -> Canvas:
    """A named canvas (``CANVASES``) or ``HALF:CELL``; ValueError naming what is expected."""
    if text in CANVASES:
        return CANVASES[text]
    bad = ValueError(f"map canvas must be one of {sorted(CANVASES)} or HALF:CELL with 2*HALF a multiple of CELL "
                     f"(e.g. 25:0.25), got {text!r}")
    try:
        half, cell = (float(x) for x in text.split(":"))
    except ValueError:
        raise bad from None
    if not (half > 0 and cell > 0 and abs(round(2 * half / cell) - 2 * half / cell) < 1e-6):
        raise bad
    return Canvas(-half, half, -half, half, cell)
