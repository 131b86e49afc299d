"""A local ground estimate per keyframe: a height grid fitted to the lowest LiDAR returns.

Used by lifting (box bottoms sit on the ground; ground points leave the masks before the
medoid) and by the LiDAR-only boxes (height above the local ground, not above one modal
height). The grid is square cells of `cell_m` in the frame of the points given (lifting: global):

1. per cell, the `quantile` of the heights of its points (a low quantile, robust to a few
   returns below the ground: multipath, noise);
2. cells more than `max_step_m` above the 20th percentile of their neighbourhood (`window_cells`) are
   not ground (the roof or bonnet of a car that hides the ground) and are dropped;
3. empty cells take the value of the nearest ground cell; a frame without any point gives
   no grid (callers fall back to the lowest point of each object).

Everything is vectorised over points and cells (one sort, one percentile filter, one distance
transform); a 90k-point, 60 x 60 m keyframe takes a few milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from cm3d_pipeline.labeling.config import GroundConfig

# The neighbourhood's reference height: its 20th percentile cell, so a vehicle covering up to
# ~80 % of the window's cells still stands out from the road around it.
LOCAL_PERCENTILE = 20


@dataclass(frozen=True)
class GroundGrid:
    """Ground height per cell of a square grid, every cell filled.

    Attributes:
        origin_xy: (2,) coordinates of the lower corner of cell (0, 0), metres.
        cell_m: cell size, metres.
        heights: (H, W) ground height per cell (row = y, column = x), metres.
        measured: (H, W) bool, True where the height came from the cell's own points.
        margin_m: points lower than ground + margin are ground (GroundConfig.margin_m).
    """

    origin_xy: NDArray
    cell_m: float
    heights: NDArray
    measured: NDArray
    margin_m: float

    def height_at(self, xy: NDArray) -> NDArray:
        """(B,) ground height under each (B, 2) point; points outside the grid take the nearest edge cell."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        h, w = self.heights.shape
        col = np.clip(np.floor((xy[:, 0] - self.origin_xy[0]) / self.cell_m).astype(np.int64), 0, w - 1)
        row = np.clip(np.floor((xy[:, 1] - self.origin_xy[1]) / self.cell_m).astype(np.int64), 0, h - 1)
        return self.heights[row, col]

    def above_ground(self, points: NDArray) -> NDArray:
        """(N,) height of each (N, >=3) point above the ground under it, metres."""
        pts = np.asarray(points, dtype=np.float64)
        return pts[:, 2] - self.height_at(pts[:, :2])

    def off_ground(self, points: NDArray) -> NDArray:
        """(N,) bool: the point is at least `margin_m` above the ground under it (not ground)."""
        return self.above_ground(points) >= self.margin_m

    @property
    def measured_fraction(self) -> float:
        """Share of cells with a height of their own (the rest are filled from neighbours)."""
        return float(self.measured.mean()) if self.measured.size else 0.0


def estimate_ground(points: NDArray, config: GroundConfig) -> GroundGrid | None:
    """The ground height grid of (N, >=3) points (x, y, z in one frame, metres), or None without points.

    The grid covers the points within `config.range_m` of their xy median (so one far outlier
    cannot make it huge).
    """
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.all(np.isfinite(pts[:, :3]), axis=1)] if len(pts) else pts
    if len(pts) == 0:
        return None
    centre = np.median(pts[:, :2], axis=0)
    near = np.all(np.abs(pts[:, :2] - centre) <= config.range_m, axis=1)
    pts = pts[near]
    origin = centre - config.range_m
    side = max(1, int(np.ceil(2 * config.range_m / config.cell_m)))
    col = np.clip(np.floor((pts[:, 0] - origin[0]) / config.cell_m).astype(np.int64), 0, side - 1)
    row = np.clip(np.floor((pts[:, 1] - origin[1]) / config.cell_m).astype(np.int64), 0, side - 1)
    cell = row * side + col
    low = _cell_quantile(cell, pts[:, 2], config.quantile, side * side)
    measured = np.isfinite(low)
    if config.max_step_m < np.inf and measured.any():
        filled = _fill_nearest(low, measured).reshape(side, side)
        local = ndimage.percentile_filter(filled, LOCAL_PERCENTILE, size=config.window_cells, mode="nearest").ravel()
        measured &= ~(low > local + config.max_step_m)
    if not measured.any():
        return None
    heights = _fill_nearest(low, measured)
    return GroundGrid(origin, config.cell_m, heights.reshape(side, side), measured.reshape(side, side), config.margin_m)


def _cell_quantile(cell: NDArray, z: NDArray, q: float, num_cells: int) -> NDArray:
    """(num_cells,) the q-quantile (lower value) of z per cell, NaN for empty cells.

    One argsort of a float key, the cell plus the height scaled into [0, 1): the order of a
    lexsort by (cell, z) at 5x its speed (90k points: 4 ms against 22), exact but for heights
    closer than ~1e-10 of their range, whose values then differ by as little.
    """
    out = np.full(num_cells, np.nan)
    if not len(z):
        return out
    key = cell + (z - z.min()) / (float(np.ptp(z)) * (1 + 1e-7) + 1e-12)
    order = np.argsort(key)
    counts = np.bincount(cell, minlength=num_cells)
    starts = np.cumsum(counts) - counts
    has = counts > 0
    pick = starts[has] + np.floor(q * (counts[has] - 1)).astype(np.int64)
    out[has] = z[order][pick]
    return out


def _fill_nearest(values: NDArray, valid: NDArray) -> NDArray:
    """values (flat, square grid) with every invalid cell replaced by the nearest valid one."""
    side = int(round(np.sqrt(values.size)))
    grid = values.reshape(side, side)
    ok = valid.reshape(side, side)
    if ok.all():
        return grid.copy().ravel()
    idx = ndimage.distance_transform_edt(~ok, return_distances=False, return_indices=True)
    return grid[idx[0], idx[1]].ravel()
