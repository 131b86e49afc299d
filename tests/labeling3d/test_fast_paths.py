"""The 3D stages' fast paths equal their straightforward references bit for bit, on seeded random data.

Each optimisation (issue 25 item 3) keeps its plain version beside it in the library as the oracle:
per-object motion (batched rasters and FFTs, only the correlation rows the score reads), the
L-shape fit in cache-sized blocks, the ground grid's neighbourhood percentile at measured cells
only, and the BEV boxes' ground height and rectangle heights.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from cm3d_pipeline.labeling import bev, ground, motion, shape_fit
from cm3d_pipeline.labeling.config import BevConfig, GroundConfig, MotionConfig


def _moving_object(rng: np.random.Generator, lags_s: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keyframe points of a box-shaped object far from the origin, its past sweeps shifted by a random velocity, clutter."""
    size = rng.uniform(0.5, 6.0)
    now = rng.uniform(-1, 1, size=(int(rng.integers(5, 400)), 2)) * [size, size / 2] + rng.normal(size=2) * 50
    velocity = rng.normal(size=2) * rng.choice([0.0, 3.0, 10.0])
    past, lag = [], []
    for k in lags_s:
        shifted = now[rng.random(len(now)) < 0.8] - velocity * k + rng.normal(size=2) * 0.02
        clutter = rng.uniform(-8, 8, size=(int(rng.integers(0, 50)), 2)) + now.mean(axis=0)
        past.append(np.vstack([shifted, clutter]))
        lag += [k] * len(past[-1])
    return now, np.vstack(past), np.array(lag)


def _same_motion(a: motion.ObjectMotion, b: motion.ObjectMotion) -> bool:
    return np.array_equal(a.velocity, b.velocity) and a.moving == b.moving and a.gain == b.gain


@pytest.mark.parametrize("seed", range(4))
def test_motion_equals_the_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    lag_sets = [[0.05, 0.1], [0.1, 0.2], [0.1], [-0.1, 0.1], [0.05, 0.1, 0.15, 0.2]]
    moving = 0
    for _ in range(40):
        now, past, lag = _moving_object(rng, lag_sets[int(rng.integers(len(lag_sets)))])
        config = MotionConfig(cell_m=float(rng.choice([0.1, 0.2, 0.3])), min_points=int(rng.choice([1, 10])))
        speed = float(rng.choice([3.0, 10.0, 20.0]))
        fast = motion.estimate_motion(now, past, lag, config, speed)
        assert _same_motion(fast, motion.estimate_motion_reference(now, past, lag, config, speed))
        moving += fast.moving
    assert moving > 0  # the comparison covers moving objects, not only static ones


def test_correlation_rows_and_score_grid_equal_the_full_map_and_meshgrid_score() -> None:
    rng = np.random.default_rng(7)
    n, cell, lags = 37, 0.2, np.array([0.1, 0.2])
    spectrum = np.fft.rfft2(rng.random((n, n)), s=(2 * n, 2 * n)) * np.conj(np.fft.rfft2(rng.random((n, n)), s=(2 * n, 2 * n)))
    full = np.fft.irfft2(spectrum, s=(2 * n, 2 * n))
    grid = np.arange(-10, 11) * (cell / lags.max())
    maps = [motion._correlation_rows(spectrum, motion._rows_needed(grid, k, cell, 2 * n), 2 * n) for k in lags]
    for rows, values in maps:
        assert np.array_equal(values, full[rows])
    vx, vy = np.meshgrid(grid, grid)
    assert np.array_equal(motion._score_grid(maps, lags, grid, cell, 2 * n), motion._score([full, full], lags, vx, vy, cell, n))
    assert motion._zero_score(maps) == motion._score([full, full], lags, np.zeros(1), np.zeros(1), cell, n)[0]


def test_rasters_equal_one_raster_at_a_time() -> None:
    rng = np.random.default_rng(8)
    parts = [rng.uniform(-4, 4, size=(int(rng.integers(0, 300)), 2)) for _ in range(3)]
    batch = motion._rasters(parts, 3.0, 0.2, 31)
    for part, raster in zip(parts, batch):
        assert np.array_equal(raster, motion._raster(part, 3.0, 0.2, 31))


@pytest.mark.parametrize("seed", range(3))
def test_lshape_axes_equals_the_reference_in_place_and_in_blocks(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for m in [1, 2, 3, 40, shape_fit._FIT_BLOCK_ROWS] + [int(v) for v in rng.integers(1, 4 * shape_fit._FIT_BLOCK_ROWS, 6)]:
        xy = rng.normal(size=(m, 2)) * rng.uniform(0.1, 3, 2) + rng.normal(size=2) * 100
        if rng.random() < 0.3:
            xy = np.round(xy, 1)  # ties between points
        step = float(rng.choice([shape_fit.YAW_STEP_RAD, np.deg2rad(5.0), 0.7]))
        fast, ref = shape_fit.lshape_axes(xy, step_rad=step), shape_fit.lshape_axes_reference(xy, step_rad=step)
        assert fast.yaw_rad == ref.yaw_rad and np.array_equal(fast.extents_m, ref.extents_m)


def test_local_percentile_equals_scipys_filter_at_the_given_cells() -> None:
    rng = np.random.default_rng(9)
    grid = np.round(rng.normal(size=(23, 31)), 1)  # ties, as in real height grids
    for size in (1, 3, 7):
        at = rng.choice(grid.size, 60, replace=False)
        full = ndimage.percentile_filter(grid, ground.LOCAL_PERCENTILE, size=size, mode="nearest").ravel()
        assert np.array_equal(ground._local_percentile(grid, at, ground.LOCAL_PERCENTILE, size), full[at])


def _same_grid(a: ground.GroundGrid | None, b: ground.GroundGrid | None) -> bool:
    if a is None or b is None:
        return a is b
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("origin_xy", "heights", "measured")) and a.cell_m == b.cell_m


@pytest.mark.parametrize("seed", range(3))
def test_ground_equals_the_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for t in range(30):
        n = int(rng.integers(0, 3000))
        pts = rng.normal(size=(n, 3)) * [rng.uniform(1, 50), rng.uniform(1, 50), 1]
        if n and t % 4 == 0:
            pts[rng.integers(0, n, 3)] = np.nan
        if n and t % 5 == 0:
            pts[0, 0] = 1e4  # an outlier outside the grid's range
        config = GroundConfig(cell_m=float(rng.choice([0.5, 1.0, 2.0])), range_m=float(rng.choice([5.0, 20.0, 80.0])),
                              window_cells=int(rng.choice([1, 3, 7])), max_step_m=float(rng.choice([0.05, 0.3, np.inf])),
                              quantile=float(rng.uniform(0, 1)))
        assert _same_grid(ground.estimate_ground(pts, config), ground.estimate_ground_reference(pts, config))


def test_bev_ground_height_and_rectangle_heights_equal_the_references() -> None:
    rng = np.random.default_rng(10)
    z = np.concatenate([rng.normal(-1.8, 0.01, 5000), rng.uniform(-2, 3, 3000)])
    for bin_m in (0.01, 0.05):
        assert bev._ground_height(z, bin_m) == bev._ground_height_reference(z, bin_m)
    assert bev._ground_height(np.array([-1e6, 0.0, 0.0, 5.0]), 0.01) == 0.0  # a span too wide for a histogram
    pts = np.column_stack([np.round(rng.uniform(-30, 30, (20000, 2)), 2), rng.normal(size=20000)])  # equal x values
    rect = np.column_stack([rng.uniform(-25, 25, (40, 2)), rng.uniform(2, 6, 40), rng.uniform(1, 2, 40),
                            rng.uniform(-np.pi / 2, np.pi / 2, 40), np.ones(40)])
    for fast, ref in zip(bev._heights(pts, rect), bev._heights_reference(pts, rect)):
        assert np.array_equal(fast, ref)


def test_bev_without_colour_has_the_same_occupancy() -> None:
    rng = np.random.default_rng(11)
    pts = np.column_stack([rng.uniform(-30, 30, (5000, 2)), rng.normal(-1.0, 1.0, 5000), rng.uniform(0, 100, 5000)])
    plain, coloured = bev.render_bev(pts, BevConfig(), colour=False), bev.render_bev(pts, BevConfig())
    assert plain.rgb is None and coloured.rgb is not None
    assert np.array_equal(plain.occupied, coloured.occupied) and plain.ground_z_m == coloured.ground_z_m
