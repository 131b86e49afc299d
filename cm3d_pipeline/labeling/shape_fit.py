"""Box heading and centre from an object's own LiDAR points in bird's-eye view.

Without a map every box used to get one fixed heading. Here the heading comes from the points:

- `lshape_axes`: the rectangle orientation (mod 90 degrees) that best explains the points by
  the closeness criterion of L-shape fitting (Zhang et al., "Efficient L-shape fitting for
  vehicle detection using laser scanners", IV 2017): points hug the visible faces of a box.
  One vectorised search over yaw candidates (no per-point loop), in cache-sized blocks of points.
- `choose_heading`: which of the two axes is the object's long side (the visible extent says so
  when it is clearly longer than the class's short side; otherwise the axis nearer a reference
  direction: its motion, else the road, else the ego heading), the heading along or across it
  (a barrier's heading crosses its long side), and which way the object faces (the reference).
- `anchored_centre`: the prior-size box placed against the faces the sensor sees: along each
  box axis whose visible extent is shorter than the box, the box starts at the face nearest the
  ego. This replaces the medoid push of METHOD.md (compensate_centres) when switched on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.geometry import wrap_angle

YAW_STEP_RAD = np.deg2rad(1.0)
_MIN_EDGE_DISTANCE_M = 0.01
_ELONGATED_MARGIN_M = 0.4
_FIT_BLOCK_ROWS = 1024  # rows of lshape_axes' (points, yaw) blocks; up to this many points whole arrays are as fast


@dataclass(frozen=True)
class AxesFit:
    """The best rectangle orientation of a point set.

    Attributes:
        yaw_rad: orientation of the first axis, in [0, pi/2).
        extents_m: (2,) visible extent of the points along the first and second axis.
    """

    yaw_rad: float
    extents_m: NDArray


def lshape_axes(xy: NDArray, *, step_rad: float = YAW_STEP_RAD) -> AxesFit:
    """Rectangle orientation of (M, 2) BEV points by the L-shape closeness criterion.

    For each candidate yaw the points are projected on the two rectangle axes; each point's
    distance to the nearer of the rectangle's edges (on either axis) is floored at 1 cm, and
    the yaw with the largest sum of inverse distances wins. The arithmetic is that of
    `lshape_axes_reference` (the result is equal bit for bit) without its dozen (M, yaw)
    temporaries: up to `_FIT_BLOCK_ROWS` points on two arrays written in place, above that on
    cache-sized blocks of rows (the sum carries across blocks in the same row order); half the
    time on 5k points, a third less on a frame's mix.
    """
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    angles = np.arange(0.0, np.pi / 2, step_rad)
    if len(pts) == 0 or len(angles) < 2:  # one column would be summed pairwise, not row by row
        return lshape_axes_reference(pts, step_rad=step_rad)
    pts = pts - pts.mean(axis=0)
    c, s = np.cos(angles), np.sin(angles)
    if len(pts) <= _FIT_BLOCK_ROWS:
        return _lshape_in_place(pts, angles, c, s)
    proj = _project(pts, c, s)
    hi1, lo1, hi2, lo2 = (np.full(len(angles), v) for v in (-np.inf, np.inf, -np.inf, np.inf))
    for rows in _blocks(len(pts)):
        np.maximum(hi1, proj[0, rows].max(axis=0), out=hi1)
        np.minimum(lo1, proj[0, rows].min(axis=0), out=lo1)
        np.maximum(hi2, proj[1, rows].max(axis=0), out=hi2)
        np.minimum(lo2, proj[1, rows].min(axis=0), out=lo2)
    carry = np.zeros((_FIT_BLOCK_ROWS + 1, len(angles)))  # row 0: the running sum, so the sum stays row by row
    scratch = np.empty((_FIT_BLOCK_ROWS, len(angles)))
    for rows in _blocks(len(pts)):
        p1, p2 = proj[0, rows], proj[1, rows]
        d, t = carry[1:len(p1) + 1], scratch[:len(p1)]
        np.subtract(hi1, p1, out=d)
        np.subtract(p1, lo1, out=t)
        np.minimum(d, t, out=d)
        np.subtract(hi2, p2, out=t)
        np.minimum(d, t, out=d)
        np.subtract(p2, lo2, out=t)
        np.minimum(d, t, out=d)
        np.maximum(d, _MIN_EDGE_DISTANCE_M, out=d)
        np.divide(1.0, d, out=d)
        carry[0] = carry[:len(p1) + 1].sum(axis=0)
    best = int(np.argmax(carry[0]))
    return AxesFit(float(angles[best]), np.array([np.ptp(proj[0, :, best]), np.ptp(proj[1, :, best])]))


def _lshape_in_place(pts: NDArray, angles: NDArray, c: NDArray, s: NDArray) -> AxesFit:
    """lshape_axes_reference's arithmetic on centred (M, 2) points with two (M, A) arrays written in place."""
    p1, p2 = _project(pts, c, s)
    hi1, lo1, hi2, lo2 = p1.max(axis=0), p1.min(axis=0), p2.max(axis=0), p2.min(axis=0)
    d = hi1 - p1
    np.minimum(d, np.subtract(p1, lo1, out=p1), out=d)
    np.minimum(d, np.minimum(np.subtract(hi2, p2), np.subtract(p2, lo2, out=p2), out=p2), out=d)
    np.maximum(d, _MIN_EDGE_DISTANCE_M, out=d)
    best = int(np.argmax(np.divide(1.0, d, out=d).sum(axis=0)))
    return AxesFit(float(angles[best]), np.array([hi1[best] - lo1[best], hi2[best] - lo2[best]]))


def _blocks(num_rows: int) -> list[slice]:
    """Consecutive row slices of at most _FIT_BLOCK_ROWS rows covering range(num_rows)."""
    return [slice(r, min(r + _FIT_BLOCK_ROWS, num_rows)) for r in range(0, num_rows, _FIT_BLOCK_ROWS)]


def _project(pts: NDArray, c: NDArray, s: NDArray) -> NDArray:
    """(2, M, A) coordinates of (M, 2) points on the two axes of each of A yaws, block by block
    with lshape_axes_reference's arithmetic (x c + y s and (-x) s + y c)."""
    x, y, neg_x = pts[:, :1], pts[:, 1:], -pts[:, :1]
    out = np.empty((2, len(pts), len(c)))
    scratch = np.empty((_FIT_BLOCK_ROWS, len(c)))
    for rows in _blocks(len(pts)):
        p1, p2, t = out[0, rows], out[1, rows], scratch[:rows.stop - rows.start]
        np.multiply(x[rows], c, out=p1)
        np.multiply(y[rows], s, out=t)
        np.add(p1, t, out=p1)
        np.multiply(neg_x[rows], s, out=p2)
        np.multiply(y[rows], c, out=t)
        np.add(p2, t, out=p2)
    return out


def lshape_axes_reference(xy: NDArray, *, step_rad: float = YAW_STEP_RAD) -> AxesFit:
    """lshape_axes on whole (M, yaw) arrays, the straightforward way (its test oracle; small point sets use it)."""
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    pts = pts - pts.mean(axis=0)
    angles = np.arange(0.0, np.pi / 2, step_rad)
    c, s = np.cos(angles), np.sin(angles)
    p1 = pts[:, :1] * c + pts[:, 1:] * s  # (M, A)
    p2 = -pts[:, :1] * s + pts[:, 1:] * c
    d1 = np.minimum(p1.max(axis=0) - p1, p1 - p1.min(axis=0))
    d2 = np.minimum(p2.max(axis=0) - p2, p2 - p2.min(axis=0))
    closeness = (1.0 / np.maximum(np.minimum(d1, d2), _MIN_EDGE_DISTANCE_M)).sum(axis=0)
    best = int(np.argmax(closeness))
    extents = np.array([np.ptp(p1[:, best]), np.ptp(p2[:, best])])
    return AxesFit(float(angles[best]), extents)


def choose_heading(fit: AxesFit, length_m: float, width_m: float, reference_yaw_rad: float) -> float:
    """The box yaw from an axes fit: which axis is the heading, and which way along it.

    The object's long side lies along the fitted axis with the clearly longer visible extent
    (longer than the prior's short side by 0.4 m); when the visible part does not say (a rear
    face, a few points), along the axis nearer the reference direction. The heading is that long
    side for classes whose prior length is the longer side (cars), and across it for the others
    (nuScenes barriers: 0.5 m long, 2.5 m wide).

    Args:
        fit: the L-shape orientation and visible extents.
        length_m, width_m: the class prior's size (length along the heading).
        reference_yaw_rad: the direction the object's long side most likely runs (its motion,
            the road, the ego); the heading faces the same way.

    Returns:
        yaw in (-pi, pi].
    """
    long_axis = visible_long_axis(fit, length_m, width_m)
    if long_axis is None:  # the visible part does not say which side is the long one: the reference decides
        d1 = abs(wrap_angle(2 * (fit.yaw_rad - reference_yaw_rad))) / 2
        d2 = abs(wrap_angle(2 * (fit.yaw_rad + np.pi / 2 - reference_yaw_rad))) / 2
        long_axis = fit.yaw_rad if d1 <= d2 else fit.yaw_rad + np.pi / 2
    axis = long_axis if length_m >= width_m else long_axis + np.pi / 2
    return float(facing(axis, reference_yaw_rad))


def visible_long_axis(fit: AxesFit, length_m: float, width_m: float) -> float | None:
    """Yaw (mod pi) of the object's long side when its visible extent says which one it is, else None.

    It does when one fitted extent exceeds the prior's short side by 0.4 m (and the prior is
    elongated); a rear face alone or a few points do not.
    """
    e1, e2 = fit.extents_m
    short_side = min(length_m, width_m)
    if max(e1, e2) > short_side + _ELONGATED_MARGIN_M and max(length_m, width_m) > short_side:
        return fit.yaw_rad if e1 >= e2 else fit.yaw_rad + np.pi / 2
    return None


def facing(axis_yaw_rad: float | NDArray, reference_yaw_rad: float | NDArray) -> NDArray:
    """The direction of an axis (yaw mod pi) closest to the reference direction, in (-pi, pi]."""
    axis = np.asarray(axis_yaw_rad, dtype=np.float64)
    flip = np.abs(wrap_angle(axis - reference_yaw_rad)) > np.pi / 2
    return np.asarray(wrap_angle(axis + np.where(flip, np.pi, 0.0)))


def anchored_centre(xy: NDArray, yaw_rad: float, length_m: float, width_m: float, ego_xy: NDArray,
                    *, quantile: float = 0.02) -> NDArray:
    """(2,) centre of a length x width box at yaw_rad placed against the visible faces of (M, 2) points.

    Along each box axis the points span [lo, hi] (the `quantile` and 1 - `quantile` of their
    coordinates, robust to a few stray points). If the span is shorter than the box, the box
    starts at the face the ego sees (lo when the ego lies below lo, hi when above); if the ego
    lies within the span, or the span is longer than the box, the box is centred on the span.
    """
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    origin = pts.mean(axis=0)
    axes = np.array([[np.cos(yaw_rad), np.sin(yaw_rad)], [-np.sin(yaw_rad), np.cos(yaw_rad)]])
    local = (pts - origin) @ axes.T  # (M, 2) along length, along width
    ego = (np.asarray(ego_xy, dtype=np.float64) - origin) @ axes.T
    lo, hi = np.quantile(local, [quantile, 1 - quantile], axis=0)  # one partition for both
    size = np.array([length_m, width_m])
    centre = (lo + hi) / 2
    short = hi - lo < size
    centre = np.where(short & (ego <= lo), lo + size / 2, centre)
    centre = np.where(short & (ego >= hi), hi - size / 2, centre)
    return origin + centre @ axes
