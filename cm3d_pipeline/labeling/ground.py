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

Everything is vectorised over points and cells (one sort, one neighbourhood percentile, one
distance transform); a 90k-point, 60 x 60 m keyframe takes a few milliseconds. The percentile of
step 2 is computed only at the measured cells (`_local_percentile`, a few per cent of the grid):
the same values as scipy's percentile_filter over the whole grid (`estimate_ground_reference`,
the test oracle), whose 160 x 160 pass cost more than the rest of the estimate.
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
    x, y, z = _finite_columns(points)
    if len(x) == 0:
        return None
    centre = np.array([np.median(x), np.median(y)])
    near = (np.abs(x - centre[0]) <= config.range_m) & (np.abs(y - centre[1]) <= config.range_m)
    if not near.all():
        x, y, z = x[near], y[near], z[near]
    origin = centre - config.range_m
    side = max(1, int(np.ceil(2 * config.range_m / config.cell_m)))
    col = np.clip(np.floor((x - origin[0]) / config.cell_m).astype(np.int64), 0, side - 1)
    row = np.clip(np.floor((y - origin[1]) / config.cell_m).astype(np.int64), 0, side - 1)
    low = _cell_quantile(row * side + col, z, config.quantile, side * side)
    measured = np.isfinite(low)
    if config.max_step_m < np.inf and measured.any():
        filled = _fill_nearest(low, measured).reshape(side, side)
        at = np.flatnonzero(measured)
        local = _local_percentile(filled, at, LOCAL_PERCENTILE, config.window_cells)
        measured[at[low[at] > local + config.max_step_m]] = False
    if not measured.any():
        return None
    heights = _fill_nearest(low, measured)
    return GroundGrid(origin, config.cell_m, heights.reshape(side, side), measured.reshape(side, side), config.margin_m)


def estimate_ground_reference(points: NDArray, config: GroundConfig) -> GroundGrid | None:
    """The straightforward estimate_ground (scipy's percentile filter over the whole grid): its test oracle."""
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.all(np.isfinite(pts[:, :3]), axis=1)] if len(pts) else pts
    if len(pts) == 0:
        return None
    centre = np.median(pts[:, :2], axis=0)
    pts = pts[np.all(np.abs(pts[:, :2] - centre) <= config.range_m, axis=1)]
    origin = centre - config.range_m
    side = max(1, int(np.ceil(2 * config.range_m / config.cell_m)))
    col = np.clip(np.floor((pts[:, 0] - origin[0]) / config.cell_m).astype(np.int64), 0, side - 1)
    row = np.clip(np.floor((pts[:, 1] - origin[1]) / config.cell_m).astype(np.int64), 0, side - 1)
    low = _cell_quantile(row * side + col, pts[:, 2], config.quantile, side * side)
    measured = np.isfinite(low)
    if config.max_step_m < np.inf and measured.any():
        filled = _fill_nearest(low, measured).reshape(side, side)
        local = ndimage.percentile_filter(filled, LOCAL_PERCENTILE, size=config.window_cells, mode="nearest").ravel()
        measured &= ~(low > local + config.max_step_m)
    if not measured.any():
        return None
    heights = _fill_nearest(low, measured)
    return GroundGrid(origin, config.cell_m, heights.reshape(side, side), measured.reshape(side, side), config.margin_m)


def _finite_columns(points: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """x, y, z (float64) of the (N, >=3) points whose three coordinates are finite (no copy when all are)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return pts[:0, 0], pts[:0, 0], pts[:0, 0]
    if not np.isfinite(pts[:, :3]).all():
        pts = pts[np.all(np.isfinite(pts[:, :3]), axis=1)]
    return pts[:, 0], pts[:, 1], pts[:, 2]


def _local_percentile(grid: NDArray, at: NDArray, percentile: float, size: int) -> NDArray:
    """(K,) ndimage.percentile_filter(grid, percentile, size, mode="nearest") at the flat cells `at`.

    Each window's values are gathered (edges clamped, as mode "nearest") and the element of
    scipy's rank int(size^2 * percentile / 100) selected: the same element the full filter picks.
    """
    h, w = grid.shape
    rank = int(float(size * size) * percentile / 100.0)
    rank = min(rank, size * size - 1)
    r, c = np.divmod(at, w)
    offsets = np.arange(size) - size // 2
    rows = np.clip(r[:, None] + offsets, 0, h - 1)  # (K, size)
    cols = np.clip(c[:, None] + offsets, 0, w - 1)
    window = grid[rows[:, :, None], cols[:, None, :]].reshape(len(at), size * size)
    return np.partition(window, rank, axis=1)[:, rank]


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
    out[has] = z[order[pick]]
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
