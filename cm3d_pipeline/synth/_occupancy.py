"""Which bird's-eye footprints are taken at which times: the no-overlap rule of object placement."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def footprint_corners(x: NDArray, y: NDArray, yaw: NDArray, length: float, width: float) -> NDArray:
    """Corners (..., 4, 2) of rectangles centred at (x, y) with heading `yaw` (counter-clockwise)."""
    x, y, yaw = (np.asarray(v, dtype=np.float64) for v in (x, y, yaw))
    hl, hw = length / 2, width / 2
    lx = np.array([hl, -hl, -hl, hl])
    ly = np.array([hw, hw, -hw, -hw])
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    return np.stack([x[..., None] + c * lx - s * ly, y[..., None] + s * lx + c * ly], axis=-1)


def rectangles_overlap(a: NDArray, b: NDArray) -> NDArray:
    """Separating-axis test for rectangles a, b (..., 4, 2) (broadcast); True where they overlap."""
    ea = a[..., 1:3, :] - a[..., 0:2, :]  # two edge directions of each rectangle
    eb = b[..., 1:3, :] - b[..., 0:2, :]
    axes = np.concatenate([ea, eb], axis=-2)  # (..., 4, 2); edge directions of a rectangle are its normals too
    pa = np.einsum("...kd,...cd->...kc", axes, a)
    pb = np.einsum("...kd,...cd->...kc", axes, b)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(-1)


class Occupancy:
    """Footprints (rectangles) over a fixed list of times; a new one fits if it touches none.

    Args:
        times_s: (T,) sample times in seconds; a moving footprint is checked at each.
        margin_m: clearance kept between footprints (each is grown by margin / 2 per side).
    """

    def __init__(self, times_s: NDArray, margin_m: float) -> None:
        self.times_s = np.asarray(times_s, dtype=np.float64)
        self.margin_m = float(margin_m)
        self._corners = np.zeros((0, len(self.times_s), 4, 2))
        self._centres = np.zeros((0, len(self.times_s), 2))
        self._radii = np.zeros(0)

    def _grow(self, x: NDArray, y: NDArray, yaw: NDArray, length: float, width: float, extra_m: float) -> NDArray:
        g = self.margin_m + 2 * extra_m
        xs = np.broadcast_to(np.asarray(x, dtype=np.float64), self.times_s.shape)
        ys = np.broadcast_to(np.asarray(y, dtype=np.float64), self.times_s.shape)
        yaws = np.broadcast_to(np.asarray(yaw, dtype=np.float64), self.times_s.shape)
        return footprint_corners(xs, ys, yaws, length + g, width + g)

    def fits(self, x: NDArray, y: NDArray, yaw: NDArray, length: float, width: float, extra_m: float = 0.0) -> bool:
        """Whether a footprint with poses (T,) (or scalars, if static) overlaps nothing taken."""
        if len(self._radii) == 0:
            return True
        corners = self._grow(x, y, yaw, length, width, extra_m)
        centre = corners.mean(axis=-2)  # (T, 2)
        radius = self._radius(length, width, extra_m)
        near = np.linalg.norm(self._centres - centre[None], axis=-1) < (self._radii[:, None] + radius)  # (K, T)
        if not near.any():
            return True
        k, t = np.nonzero(near)
        return not bool(rectangles_overlap(self._corners[k, t], corners[t]).any())

    def take(self, x: NDArray, y: NDArray, yaw: NDArray, length: float, width: float, extra_m: float = 0.0) -> None:
        """Record a footprint (grown like `fits` grows it)."""
        corners = self._grow(x, y, yaw, length, width, extra_m)
        self._corners = np.concatenate([self._corners, corners[None]])
        self._centres = np.concatenate([self._centres, corners.mean(axis=-2)[None]])
        self._radii = np.append(self._radii, self._radius(length, width, extra_m))

    def snapshot(self) -> tuple[NDArray, NDArray, NDArray]:
        """The taken footprints, for `restore` (to try a group of objects and roll back)."""
        return (self._corners, self._centres, self._radii)

    def restore(self, state: tuple[NDArray, NDArray, NDArray]) -> None:
        """Forget every footprint taken since `snapshot` returned `state`."""
        self._corners, self._centres, self._radii = state

    def _radius(self, length: float, width: float, extra_m: float) -> float:
        g = self.margin_m + 2 * extra_m
        return 0.5 * float(np.hypot(length + g, width + g))
