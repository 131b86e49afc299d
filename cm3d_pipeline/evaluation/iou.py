"""Rotated bird's-eye-view IoU and 3D IoU of upright boxes, vectorised over pairs.

Box layouts (the internal convention, any frame as long as both sides share it):

- BEV boxes: (N, 5) [x, y, length, width, yaw], metres and radians; length along the heading.
- 3D boxes: (N, 7) [x, y, z, length, width, height, yaw]; z is the box centre. Boxes are
  upright (rotation about z only); 3D IoU = BEV intersection x height overlap / union volume.

The intersection of two convex rectangles is the convex polygon spanned by the corners of each
inside the other and the crossings of their edges (at most 24 candidate points per pair). The
points are sorted by angle around their mean and the area follows from the shoelace formula,
all as fixed-size arrays, so thousands of pairs cost a few array operations. `*_pairs` functions
take aligned pairs (row i with row i); `*_matrix` functions take all pairs and skip those whose
circumscribed circles do not touch.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

_EPS = 1e-9  # metres: tolerance for "on the boundary" tests
_MAX_CELLS = 4_000_000
_MAX_PAIRS = 100_000


def bev_corners(boxes_bev: ArrayLike) -> NDArray[np.float64]:
    """(N, 4, 2) corners of BEV boxes, counter-clockwise starting front-left."""
    b = np.asarray(boxes_bev, dtype=np.float64).reshape(-1, 5)
    sx = np.array([0.5, -0.5, -0.5, 0.5])
    sy = np.array([0.5, 0.5, -0.5, -0.5])
    lx, ly = sx[None] * b[:, 2:3], sy[None] * b[:, 3:4]
    c, s = np.cos(b[:, 4])[:, None], np.sin(b[:, 4])[:, None]
    return np.stack([b[:, 0:1] + c * lx - s * ly, b[:, 1:2] + s * lx + c * ly], axis=-1)


def _inside(points: NDArray[np.float64], boxes: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(N, K) whether each of K points (N, K, 2) lies in (or on) box n, (N, 5)."""
    d = points - boxes[:, None, :2]
    c, s = np.cos(boxes[:, 4])[:, None], np.sin(boxes[:, 4])[:, None]
    u = c * d[..., 0] + s * d[..., 1]
    v = -s * d[..., 0] + c * d[..., 1]
    return (np.abs(u) <= boxes[:, None, 2] / 2 + _EPS) & (np.abs(v) <= boxes[:, None, 3] / 2 + _EPS)


def _edge_crossings(ca: NDArray[np.float64], cb: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """Crossing points (N, 16, 2) of the 4 edges of A with the 4 edges of B, and their validity."""
    p, r = ca[:, :, None, :], (np.roll(ca, -1, axis=1) - ca)[:, :, None, :]
    q, s = cb[:, None, :, :], (np.roll(cb, -1, axis=1) - cb)[:, None, :, :]
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    qp = q - p
    parallel = np.abs(denom) < 1e-12
    safe = np.where(parallel, 1.0, denom)
    t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / safe
    u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / safe
    ok = ~parallel & (t >= -_EPS) & (t <= 1 + _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)
    points = p + t[..., None] * r
    n = len(ca)
    return points.reshape(n, 16, 2), ok.reshape(n, 16)


def bev_intersection_pairs(boxes_a: ArrayLike, boxes_b: ArrayLike) -> NDArray[np.float64]:
    """(N,) intersection area (m^2) of BEV box a[i] with b[i]."""
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 5)
    if not len(a):
        return np.zeros(0)
    # Work relative to box a's centre: keeps the shoelace sums small and exact-ish far from origin.
    a_local = np.column_stack([np.zeros((len(a), 2)), a[:, 2:]])
    b_local = np.column_stack([b[:, :2] - a[:, :2], b[:, 2:]])
    ca, cb = bev_corners(a_local), bev_corners(b_local)
    cross_pts, cross_ok = _edge_crossings(ca, cb)
    pts = np.concatenate([ca, cb, cross_pts], axis=1)  # (N, 24, 2)
    ok = np.concatenate([_inside(ca, b_local), _inside(cb, a_local), cross_ok], axis=1)
    count = ok.sum(axis=1)
    centre = (pts * ok[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    rel = pts - centre[:, None, :]
    angle = np.where(ok, np.arctan2(rel[..., 1], rel[..., 0]), np.inf)
    order = np.argsort(angle, axis=1)
    rel = np.take_along_axis(rel, order[..., None], axis=1)
    ok = np.take_along_axis(ok, order, axis=1)
    rel = np.where(ok[..., None], rel, rel[:, :1, :])  # pad with the first point: zero-area edges
    nxt = np.roll(rel, -1, axis=1)
    area = 0.5 * np.abs((rel[..., 0] * nxt[..., 1] - rel[..., 1] * nxt[..., 0]).sum(axis=1))
    return np.where(count >= 3, area, 0.0)


def bev_iou_pairs(boxes_a: ArrayLike, boxes_b: ArrayLike) -> NDArray[np.float64]:
    """(N,) rotated BEV IoU of a[i] with b[i]."""
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 5)
    inter = bev_intersection_pairs(a, b)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def iou3d_pairs(boxes_a: ArrayLike, boxes_b: ArrayLike) -> NDArray[np.float64]:
    """(N,) 3D IoU of upright boxes a[i] and b[i], layout [x, y, z, l, w, h, yaw]."""
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 7)
    bev = [0, 1, 3, 4, 6]
    area = bev_intersection_pairs(a[:, bev], b[:, bev])
    top = np.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    bottom = np.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    inter = area * np.maximum(top - bottom, 0.0)
    union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def _matrix(
    pair_fn: Callable[[NDArray, NDArray], NDArray], a: NDArray, b: NDArray, length_col: int, chunk: int
) -> NDArray[np.float64]:
    """All-pairs IoU via `pair_fn` on the pairs whose circumscribed circles touch; 0 elsewhere."""
    out = np.zeros((len(a), len(b)))
    if not len(a) or not len(b):
        return out
    ra = np.hypot(a[:, length_col], a[:, length_col + 1]) / 2
    rb = np.hypot(b[:, length_col], b[:, length_col + 1]) / 2
    chunk = max(1, min(chunk, _MAX_CELLS // len(b)))  # bound the (chunk, Nb) distance block
    for start in range(0, len(a), chunk):
        sl = slice(start, start + chunk)
        d2 = ((a[sl, None, :2] - b[None, :, :2]) ** 2).sum(-1)
        i, j = np.nonzero(d2 <= (ra[sl, None] + rb[None, :] + _EPS) ** 2)
        for k in range(0, len(i), _MAX_PAIRS):  # bound the (pairs, 24, 2) polygon arrays
            ii, jj = i[k:k + _MAX_PAIRS] + start, j[k:k + _MAX_PAIRS]
            out[ii, jj] = pair_fn(a[ii], b[jj])
    return out


def bev_iou_matrix(boxes_a: ArrayLike, boxes_b: ArrayLike, *, chunk: int = 1024) -> NDArray[np.float64]:
    """(Na, Nb) rotated BEV IoU of every box of a with every box of b, layout (N, 5)."""
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 5)
    return _matrix(bev_iou_pairs, a, b, 2, chunk)


def iou3d_matrix(boxes_a: ArrayLike, boxes_b: ArrayLike, *, chunk: int = 1024) -> NDArray[np.float64]:
    """(Na, Nb) 3D IoU of every box of a with every box of b, layout (N, 7)."""
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 7)
    return _matrix(iou3d_pairs, a, b, 3, chunk)
