"""Back-to-front order of boxes for the painter's algorithm, exact for disjoint footprints.

Two boxes standing on the ground whose bird's-eye footprints are disjoint are separated by a
vertical plane (one of the footprints' edge normals is a separating axis). A ray from the
camera that meets both crosses that plane once, so it meets the box on the camera's side
first: that box must be painted later. These pairwise rules, for boxes whose image regions
overlap, are sorted topologically (farthest first among the free ones); sorting by centre
distance alone fails for a long bus beside a short car.
"""

from __future__ import annotations

import heapq

import numpy as np
from numpy.typing import NDArray


def _front_of_pairs(footprints: NDArray, camera_xy: NDArray, pairs: NDArray) -> NDArray:
    """For pairs (P, 2) of footprint indices: 0 if the first is in front, 1 if the second, -1 unknown."""
    a = footprints[pairs[:, 0]]  # (P, 4, 2)
    b = footprints[pairs[:, 1]]
    axes = np.concatenate([a[:, 1:3] - a[:, 0:2], b[:, 1:3] - b[:, 0:2]], axis=1)  # (P, 4, 2)
    axes = axes / np.maximum(np.linalg.norm(axes, axis=2, keepdims=True), 1e-12)
    pa = np.einsum("pkd,pcd->pkc", axes, a)
    pb = np.einsum("pkd,pcd->pkc", axes, b)
    pc = np.einsum("pkd,d->pk", axes, camera_xy)
    gap_ab = pb.min(2) - pa.max(2)  # > 0: a lies below b along the axis
    gap_ba = pa.min(2) - pb.max(2)
    gap = np.maximum(gap_ab, gap_ba)
    k = np.argmax(gap, axis=1)
    rows = np.arange(len(pairs))
    separated = gap[rows, k] > 0
    a_low = gap_ab[rows, k] > gap_ba[rows, k]
    split = np.where(a_low, pa.max(2)[rows, k] + gap_ab[rows, k] / 2, pb.max(2)[rows, k] + gap_ba[rows, k] / 2)
    camera_low = pc[rows, k] < split
    first_in_front = camera_low == a_low
    return np.where(separated, np.where(first_in_front, 0, 1), -1)


def paint_order(footprints: NDArray, camera_xy: NDArray, distance: NDArray, rects: NDArray) -> list[int]:
    """Indices of boxes in painting order (back to front).

    Args:
        footprints: (B, 4, 2) bird's-eye corners of each box, global frame.
        camera_xy: (2,) camera position, global frame.
        distance: (B,) camera-to-box distance, the tie-breaker (farther first).
        rects: (B, 4) image bounding rectangles (u0, v0, u1, v1) of each box's drawn faces.
    """
    n = len(distance)
    if n <= 1:
        return list(range(n))
    i, j = np.triu_indices(n, k=1)
    overlap = (rects[i, 0] <= rects[j, 2]) & (rects[j, 0] <= rects[i, 2]) & (rects[i, 1] <= rects[j, 3]) & (rects[j, 1] <= rects[i, 3])
    pairs = np.stack([i[overlap], j[overlap]], axis=1)
    after: list[list[int]] = [[] for _ in range(n)]  # after[x]: boxes painted after x
    indegree = np.zeros(n, dtype=np.int64)
    if len(pairs):
        front = _front_of_pairs(footprints, camera_xy, pairs)
        for (p, q), f in zip(pairs.tolist(), front.tolist()):
            if f < 0:  # footprints touch: fall back to distance
                f = 0 if distance[p] < distance[q] else 1
            back, fore = (q, p) if f == 0 else (p, q)
            after[back].append(fore)
            indegree[fore] += 1
    return _topological(after, indegree, distance)


def _topological(after: list[list[int]], indegree: NDArray, distance: NDArray) -> list[int]:
    n = len(indegree)
    heap = [(-float(distance[k]), k) for k in range(n) if indegree[k] == 0]
    heapq.heapify(heap)
    done = np.zeros(n, dtype=bool)
    order: list[int] = []
    while len(order) < n:
        if not heap:  # a cycle (rare with three or more boxes): break it at the farthest box left
            k = max((k for k in range(n) if not done[k]), key=lambda k: float(distance[k]))
            indegree[k] = 0
            heap.append((-float(distance[k]), k))
        _, k = heapq.heappop(heap)
        if done[k]:
            continue
        done[k] = True
        order.append(k)
        for m in after[k]:
            indegree[m] -= 1
            if indegree[m] == 0 and not done[m]:
                heapq.heappush(heap, (-float(distance[m]), m))
    return order
