"""A 2D polyline with arc length and smooth heading: the path that lanes, objects and the ego follow."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.errors import Cm3dError


def _vertex_headings(points: NDArray) -> NDArray:
    """Unwrapped tangent heading (rad) at each vertex.

    Inner vertices use central differences (exact on a uniformly sampled circle); an end
    vertex mirrors its neighbour's heading about the end segment's chord, so that a path
    sampled from an arc keeps the arc's tangent at its ends too.
    """
    seg = np.diff(points, axis=0)
    chord = np.arctan2(seg[:, 1], seg[:, 0])
    if len(points) == 2:
        return np.unwrap(np.array([chord[0], chord[0]]))
    inner = points[2:] - points[:-2]
    h = np.empty(len(points))
    h[1:-1] = np.arctan2(inner[:, 1], inner[:, 0])
    h[0] = chord[0] + _wrap(chord[0] - h[1])
    h[-1] = chord[-1] + _wrap(chord[-1] - h[-2])
    return np.unwrap(h)


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


@dataclass(frozen=True)
class Polyline:
    """An ordered 2D path in the global frame.

    Positions between vertices are linear; headings are the vertex tangents interpolated
    linearly in arc length, so yaw is continuous along a route (no jumps at vertices).
    Beyond the ends a path continues straight along its end tangent.

    Attributes:
        points_xy: (M, 2) float64 vertices in metres, M >= 2, no repeated neighbours.
        s: (M,) cumulative arc length at each vertex, metres (derived).
        headings: (M,) unwrapped tangent heading at each vertex, radians (derived).
    """

    points_xy: NDArray
    s: NDArray = field(init=False, repr=False)
    headings: NDArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_xy, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise Cm3dError(f"a polyline needs (M >= 2, 2) points, got shape {pts.shape}")
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        pts = pts[keep]
        if len(pts) < 2:
            raise Cm3dError("a polyline needs at least two distinct points")
        object.__setattr__(self, "points_xy", pts)
        object.__setattr__(self, "s", np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]))
        object.__setattr__(self, "headings", _vertex_headings(pts))

    @property
    def length(self) -> float:
        """Total arc length, metres."""
        return float(self.s[-1])

    def pose_at(self, s: NDArray | float) -> tuple[NDArray, NDArray, NDArray]:
        """Position and heading at arc lengths `s` (any shape), extrapolating straight beyond the ends.

        Returns:
            x, y in metres and yaw in radians (unwrapped), each shaped like `s`.
        """
        s = np.asarray(s, dtype=np.float64)
        sc = np.clip(s, 0.0, self.length)
        x = np.interp(sc, self.s, self.points_xy[:, 0])
        y = np.interp(sc, self.s, self.points_xy[:, 1])
        yaw = np.interp(sc, self.s, self.headings)
        beyond = s - sc  # negative before the start, positive after the end
        x = x + beyond * np.cos(yaw)
        y = y + beyond * np.sin(yaw)
        return x, y, yaw

    def offset(self, lateral_m: float) -> "Polyline":
        """The parallel path `lateral_m` to the left (positive) or right (negative), same direction."""
        n = np.stack([-np.sin(self.headings), np.cos(self.headings)], axis=1)
        return Polyline(self.points_xy + lateral_m * n)

    def reversed(self) -> "Polyline":
        """The same path travelled the other way."""
        return Polyline(self.points_xy[::-1].copy())

    def resampled(self, spacing_m: float) -> "Polyline":
        """Vertices every `spacing_m` metres of arc length (the last vertex kept exactly)."""
        n = max(1, int(np.ceil(self.length / spacing_m)))
        s = np.linspace(0.0, self.length, n + 1)
        x, y, _ = self.pose_at(s)
        return Polyline(np.stack([x, y], axis=1))

    def sub(self, s_start: float, s_end: float, spacing_m: float = 0.5) -> "Polyline":
        """The part between arc lengths `s_start` < `s_end`, resampled at `spacing_m`."""
        if s_end <= s_start:
            raise Cm3dError(f"polyline.sub needs s_start < s_end, got {s_start} and {s_end}")
        n = max(1, int(np.ceil((s_end - s_start) / spacing_m)))
        x, y, _ = self.pose_at(np.linspace(s_start, s_end, n + 1))
        return Polyline(np.stack([x, y], axis=1))

    def project(self, xy: NDArray) -> tuple[NDArray, NDArray]:
        """Arc length of the nearest path point and signed lateral offset (+left) for points (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        a, b = self.points_xy[:-1], self.points_xy[1:]
        ab = b - a
        seg_len2 = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
        rel = xy[:, None, :] - a[None]  # (N, S, 2)
        u = np.clip(np.sum(rel * ab[None], axis=2) / seg_len2[None], 0.0, 1.0)
        closest = a[None] + u[..., None] * ab[None]
        d2 = np.sum((xy[:, None, :] - closest) ** 2, axis=2)
        best = np.argmin(d2, axis=1)
        rows = np.arange(len(xy))
        s = self.s[best] + u[rows, best] * np.sqrt(seg_len2[best])
        cross = ab[best, 0] * rel[rows, best, 1] - ab[best, 1] * rel[rows, best, 0]
        return s, np.sign(cross) * np.sqrt(d2[rows, best])


def concatenate(parts: Sequence[Polyline]) -> Polyline:
    """Join paths end to start (a route through lanes and connectors); shared end points merge."""
    if not parts:
        raise Cm3dError("cannot concatenate zero polylines")
    return Polyline(np.concatenate([p.points_xy for p in parts], axis=0))


def cubic_bezier(p0: NDArray, p1: NDArray, p2: NDArray, p3: NDArray, spacing_m: float) -> Polyline:
    """A cubic Bezier curve through control points (2,) each, resampled at `spacing_m`."""
    t = np.linspace(0.0, 1.0, 200)[:, None]
    pts = ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * (t ** 2) * p2 + (t ** 3) * p3
    return Polyline(pts).resampled(spacing_m)


def arc(origin_xy: NDArray, heading0_rad: float, curvature_per_m: float, s: NDArray) -> NDArray:
    """Points (N, 2) at arc lengths `s` (signed) along a constant-curvature curve through `origin_xy`."""
    s = np.asarray(s, dtype=np.float64)
    if abs(curvature_per_m) < 1e-12:
        return origin_xy + np.stack([s * np.cos(heading0_rad), s * np.sin(heading0_rad)], axis=1)
    k = curvature_per_m
    th = heading0_rad + k * s
    dx = (np.sin(th) - np.sin(heading0_rad)) / k
    dy = -(np.cos(th) - np.cos(heading0_rad)) / k
    return origin_xy + np.stack([dx, dy], axis=1)
