"""Per-object motion from the accumulated sweeps: a BEV velocity and motion-compensated points.

Accumulation moves every past sweep into the keyframe frame with the ego's poses, which is right
for the static world and smears moving objects: a car driving at 10 m/s appears 1 m behind
itself in a sweep 0.1 s old. For one object, its keyframe-sweep points (time lag 0) and the past
sweeps' points around it (ground removed) are rasterised in BEV, blurred by one cell, and
cross-correlated (FFT) per sweep: C_k(s) = sum_x A(x + s) B_k(x). The velocity maximises
sum_k C_k(v * lag_k) over a grid of velocities one cell of the oldest sweep apart, up to
`max_speed_mps` (per class), refined by a parabola through the neighbours of the peak.
Compensation moves a past point p to p + v * lag (lag = t_keyframe - t_sweep), so the object's
points stack up. An object counts as moving only when the best match beats the zero-motion match
by `min_gain`, the speed is at least `min_speed_mps` and the peak lies within the class's
plausible speed (the disc of radius `max_speed_mps`, not just the square grid around it: on the
real AV2 snippet a parked motorcycle matched a neighbour at 20.6 m/s in a corner of that square);
a peak beyond it is a match with something else. Otherwise its velocity is 0 and its points stay.

Per object, the rasters are blurred together and transformed in one rfft2 call, and of each
inverse transform only the rows the score reads are computed (the same 1D passes); the result
equals `estimate_motion_reference` (one map per sweep, score on a meshgrid) bit for bit. One
FFT batch for all objects of a frame is not possible exactly: each object's raster has its own
size, and padding to a common one changes the rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from cm3d_pipeline.labeling.config import MotionConfig

_LAG_EPS_S = 1e-4


@dataclass(frozen=True)
class ObjectMotion:
    """An object's estimated BEV motion.

    Attributes:
        velocity: (2,) m/s in the frame of the points (lifting: global); zeros when static.
        moving: the estimate passed the gain and speed thresholds.
        gain: best match score / zero-motion match score (1.0 when nothing could be matched).
    """

    velocity: NDArray
    moving: bool
    gain: float

    @classmethod
    def static(cls) -> "ObjectMotion":
        return cls(np.zeros(2), False, 1.0)


def estimate_motion(now_xy: NDArray, past_xy: NDArray, past_lag_s: NDArray, config: MotionConfig,
                    max_speed_mps: float) -> ObjectMotion:
    """BEV velocity of an object from its keyframe points and the past points around it.

    Args:
        now_xy: (M, 2) the object's keyframe-sweep points (time lag 0), ground removed.
        past_xy: (P, 2) points of the other sweeps near the object, ground removed.
        past_lag_s: (P,) their time lags (t_keyframe - t_sweep, s; never 0).
        config: raster cell and thresholds.
        max_speed_mps: the fastest speed searched (the class's, MotionConfig.max_speed_mps).
    """
    window = _window(now_xy, past_xy, past_lag_s, config, max_speed_mps)
    if window is None:
        return ObjectMotion.static()
    now, past, lag, lags, reach, n, grid, step = window
    size = 2 * n
    rasters = _rasters([now] + [past[np.abs(lag - k) < 5e-4] for k in lags], reach, config.cell_m, n)
    spectra = np.fft.rfft2(rasters, s=(size, size))
    rows = [_rows_needed(grid, k, config.cell_m, size) for k in lags]
    maps = [_correlation_rows(spectra[0] * np.conj(spectra[i + 1]), rows[i], size) for i in range(len(lags))]
    score = _score_grid(maps, lags, grid, config.cell_m, size)
    zero = _zero_score(maps)
    return _decide(score, zero, grid, step, config, max_speed_mps)


def estimate_motion_reference(now_xy: NDArray, past_xy: NDArray, past_lag_s: NDArray, config: MotionConfig,
                              max_speed_mps: float) -> ObjectMotion:
    """estimate_motion the straightforward way (one FFT pass and a full correlation map per sweep, the
    score on a meshgrid): its test oracle and the benchmark's reference; the same result bit for bit."""
    window = _window(now_xy, past_xy, past_lag_s, config, max_speed_mps)
    if window is None:
        return ObjectMotion.static()
    now, past, lag, lags, reach, n, grid, step = window
    cell = config.cell_m
    fa = np.fft.rfft2(_raster(now, reach, cell, n), s=(2 * n, 2 * n))
    maps = []
    for k in lags:
        b = _raster(past[np.abs(lag - k) < 5e-4], reach, cell, n)
        maps.append(np.fft.irfft2(fa * np.conj(np.fft.rfft2(b, s=(2 * n, 2 * n))), s=(2 * n, 2 * n)))
    vx, vy = np.meshgrid(grid, grid)  # rows: vy, columns: vx
    score = _score(maps, lags, vx, vy, cell, n)
    zero = float(_score(maps, lags, np.zeros(1), np.zeros(1), cell, n)[0])
    return _decide(score, zero, grid, step, config, max_speed_mps)


def _window(now_xy: NDArray, past_xy: NDArray, past_lag_s: NDArray, config: MotionConfig, max_speed_mps: float) -> tuple | None:
    """The search set-up: centred points, lags, raster reach and side n, velocity grid and step; None: nothing to match."""
    now_xy = np.asarray(now_xy, dtype=np.float64).reshape(-1, 2)
    past_xy = np.asarray(past_xy, dtype=np.float64).reshape(-1, 2)
    lag = np.asarray(past_lag_s, dtype=np.float64).reshape(-1)
    if len(now_xy) < config.min_points or len(past_xy) == 0 or max_speed_mps <= 0:
        return None
    lags = np.unique(np.round(lag, 4))
    lags = lags[np.abs(lags) > _LAG_EPS_S]
    if len(lags) == 0:
        return None
    cell = config.cell_m
    centre = now_xy.mean(axis=0)
    reach = np.abs(now_xy - centre).max() + max_speed_mps * np.abs(lags).max() + 2 * cell
    n = int(np.ceil(2 * reach / cell)) + 1
    step = cell / np.abs(lags).max()
    half = int(np.ceil(max_speed_mps / step))
    grid = np.arange(-half, half + 1) * step
    return now_xy - centre, past_xy - centre, lag, lags, reach, n, grid, step


def _decide(score: NDArray, zero: float, grid: NDArray, step: float, config: MotionConfig, max_speed_mps: float) -> ObjectMotion:
    """The motion from the score over the velocity grid (rows vy, columns vx) and the zero-motion score."""
    r, c = np.unravel_index(int(np.argmax(score)), score.shape)
    best = float(score[r, c])
    gain = best / zero if zero > 0 else (np.inf if best > 0 else 1.0)
    # A peak beyond the class's plausible speed (outside the disc, or on the rim of the square grid)
    # is a match with something else: the object is left static, not given the runner-up inside.
    implausible = np.hypot(grid[c], grid[r]) > max(max_speed_mps, step) or r in (0, len(grid) - 1) or c in (0, len(grid) - 1)
    if implausible or gain < config.min_gain:
        return ObjectMotion(np.zeros(2), False, float(gain))
    v = np.array([grid[c] + _parabola(score[r, c - 1:c + 2]) * step, grid[r] + _parabola(score[r - 1:r + 2, c]) * step])
    if np.hypot(*v) < config.min_speed_mps:
        return ObjectMotion(np.zeros(2), False, float(gain))
    return ObjectMotion(v, True, float(gain))


def compensate(points_xy: NDArray, lag_s: NDArray, velocity: NDArray) -> NDArray:
    """(N, 2) BEV points moved to the keyframe time: p + v * lag (keyframe points unchanged)."""
    return np.asarray(points_xy, dtype=np.float64) + np.asarray(lag_s, dtype=np.float64)[:, None] * np.asarray(velocity)[None, :2]


def _raster(xy: NDArray, reach: float, cell: float, n: int) -> NDArray:
    """(n, n) point counts on cells of `cell` covering [-reach, reach]^2, blurred by one cell."""
    col = np.floor((xy[:, 0] + reach) / cell).astype(np.int64)
    row = np.floor((xy[:, 1] + reach) / cell).astype(np.int64)
    ok = (col >= 0) & (col < n) & (row >= 0) & (row < n)
    grid = np.bincount(row[ok] * n + col[ok], minlength=n * n).astype(np.float64).reshape(n, n)
    return ndimage.gaussian_filter(np.minimum(grid, 1.0), sigma=1.0, mode="constant")


def _rasters(parts: list[NDArray], reach: float, cell: float, n: int) -> NDArray:
    """(K, n, n) `_raster` of each (P_k, 2) point set, counted and blurred in one pass (the same values)."""
    flat = []
    for i, xy in enumerate(parts):
        col = np.floor((xy[:, 0] + reach) / cell).astype(np.int64)
        row = np.floor((xy[:, 1] + reach) / cell).astype(np.int64)
        ok = (col >= 0) & (col < n) & (row >= 0) & (row < n)
        flat.append((i * n + row[ok]) * n + col[ok])
    counts = np.bincount(np.concatenate(flat), minlength=len(parts) * n * n).astype(np.float64)
    return ndimage.gaussian_filter(np.minimum(counts.reshape(len(parts), n, n), 1.0), sigma=(0.0, 1.0, 1.0), mode="constant")


def _rows_needed(grid: NDArray, lag: float, cell: float, size: int) -> NDArray:
    """Sorted rows (shift in y, modulo size) of a sweep's correlation map that the score reads, row 0 and 1 included."""
    y0 = np.floor(grid * lag / cell).astype(np.int64)
    return np.unique(np.concatenate([y0 % size, (y0 + 1) % size, [0, 1]]))


def _correlation_rows(spectrum: NDArray, rows: NDArray, size: int) -> tuple[NDArray, NDArray]:
    """(rows, those rows of irfft2(spectrum, s=(size, size))): the same two 1D passes, the last one on `rows` only."""
    columns = np.fft.ifft(spectrum, size, axis=0)
    return rows, np.fft.irfft(columns[rows], size, axis=1)


def _score_grid(maps: list[tuple[NDArray, NDArray]], lags: NDArray, v: NDArray, cell: float, size: int) -> NDArray:
    """(V, V) `_score` on the meshgrid of v (rows vy, columns vx), from the rows `_correlation_rows` kept.

    The same products and sums in the same order; the shifts and weights are computed once per
    axis (they depend on one velocity component each) and the four corners are read in one gather.
    """
    total = np.zeros((len(v), len(v)))
    for (rows, corr), k in zip(maps, lags):
        s = v * k / cell
        i0 = np.floor(s).astype(np.int64)
        f = s - i0
        g = 1 - f
        cols = np.concatenate([i0 % size, (i0 + 1) % size])
        near = corr[np.ix_(np.searchsorted(rows, cols), cols)]  # (2V, 2V): [dy * V + row, dx * V + column]
        m = len(v)
        for dx, dy, w in ((0, 0, g[None, :] * g[:, None]), (1, 0, f[None, :] * g[:, None]), (0, 1, g[None, :] * f[:, None]),
                          (1, 1, f[None, :] * f[:, None])):
            total += w * near[dy * m:(dy + 1) * m, dx * m:(dx + 1) * m]
    return total


def _zero_score(maps: list[tuple[NDArray, NDArray]]) -> float:
    """`_score` at v = 0 (weights 1, 0, 0, 0 on the cells around shift 0), the same sums as floats."""
    total = 0.0
    for rows, corr in maps:
        r0, r1 = np.searchsorted(rows, [0, 1])
        for w, value in ((1.0, corr[r0, 0]), (0.0, corr[r0, 1]), (0.0, corr[r1, 0]), (0.0, corr[r1, 1])):
            total += w * float(value)
    return total


def _score(maps: list[NDArray], lags: NDArray, vx: NDArray, vy: NDArray, cell: float, n: int) -> NDArray:
    """sum over sweeps of C_k(v * lag_k), bilinear between cells; shapes follow vx / vy."""
    total = np.zeros(np.shape(vx))
    size = 2 * n
    for corr, k in zip(maps, lags):
        sx, sy = vx * k / cell, vy * k / cell
        x0, y0 = np.floor(sx).astype(np.int64), np.floor(sy).astype(np.int64)
        fx, fy = sx - x0, sy - y0
        for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            total += w * corr[(y0 + dy) % size, (x0 + dx) % size]
    return total


def _parabola(values: NDArray) -> float:
    """Offset in [-0.5, 0.5] of the vertex of the parabola through three samples around a peak."""
    a, b, c = values
    denom = a - 2 * b + c
    return 0.0 if denom >= 0 else float(np.clip(0.5 * (a - c) / denom, -0.5, 0.5))
