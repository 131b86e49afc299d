"""Vectorised ray casting against yawed boxes (slab method in each box's frame) and the ground plane."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.synth.world import BoxArrays

_TINY = 1e-12


def ray_box(origin: NDArray, dirs: NDArray, centre: NDArray, size: NDArray, yaw: float) -> tuple[NDArray, NDArray]:
    """Entry distance of rays into one box (slab method in the box frame).

    Args:
        origin: (3,) ray origin, global frame, metres.
        dirs: (R, 3) unit ray directions, global frame.
        centre: (3,) box centre; size: (3,) length, width, height; yaw: rotation about +z, rad.

    Returns:
        t: (R,) distance along each ray to the box surface, inf where the ray misses it or
            starts inside it (a sensor inside a box sees nothing of that box).
        cos_incidence: (R,) |cos| of the angle between the ray and the face it enters
            (0 where it misses).
    """
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # global -> box frame
    o = rot @ (np.asarray(origin, dtype=np.float64) - np.asarray(centre, dtype=np.float64))
    d = dirs @ rot.T
    d = np.where(np.abs(d) < _TINY, _TINY, d)
    half = np.asarray(size, dtype=np.float64) / 2
    inv = 1.0 / d
    t1 = (-half - o) * inv
    t2 = (half - o) * inv
    t_near = np.minimum(t1, t2)
    t_far = np.maximum(t1, t2)
    entry_axis = np.argmax(t_near, axis=1)
    t_in = np.take_along_axis(t_near, entry_axis[:, None], axis=1)[:, 0]
    t_out = t_far.min(axis=1)
    hit = (t_in <= t_out) & (t_in > 0.0)
    t = np.where(hit, t_in, np.inf)
    cos_inc = np.where(hit, np.abs(np.take_along_axis(d, entry_axis[:, None], axis=1)[:, 0]), 0.0)
    return t, cos_inc


def ray_ground(origin: NDArray, dirs: NDArray) -> NDArray:
    """Distance (R,) along rays to the ground plane z = 0 (global frame), inf for rays not going down."""
    dz = dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dz < -_TINY, -float(origin[2]) / dz, np.inf)
    return np.where(t > 0, t, np.inf)


def first_hits(origin: NDArray, dirs: NDArray, boxes: BoxArrays, ground: bool = True) -> tuple[NDArray, NDArray, NDArray]:
    """Nearest hit of every ray among all boxes and (optionally) the ground; no culling.

    Meant for a few thousand rays (tests, single pixels); the LiDAR uses `lidar.simulate_sweep`,
    which culls boxes per ray sector.

    Returns:
        t: (R,) distance to the nearest hit (inf: nothing).
        index: (R,) index into `boxes` of the box hit, -1 for the ground, -2 for nothing.
        cos_incidence: (R,) |cos| of the incidence angle at the hit.
    """
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    best = ray_ground(origin, dirs) if ground else np.full(len(dirs), np.inf)
    index = np.where(np.isfinite(best), -1, -2)
    cos_inc = np.where(np.isfinite(best), np.abs(dirs[:, 2]), 0.0)
    for b in range(len(boxes)):
        t, ci = ray_box(origin, dirs, boxes.centre[b], boxes.size[b], float(boxes.yaw[b]))
        closer = t < best
        best = np.where(closer, t, best)
        index = np.where(closer, b, index)
        cos_inc = np.where(closer, ci, cos_inc)
    return best, index, cos_inc
