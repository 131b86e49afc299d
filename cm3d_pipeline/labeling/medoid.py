"""Exact medoid of a point set in bounded memory, with deterministic subsampling above a cap.

The medoid is argmin over points x of sum over points p of ||p - x|| (METHOD.md, Cuboid). The
full N x N distance matrix is never allocated: rows are processed `chunk_rows` at a time, so
memory stays near chunk_rows x N floats. numpy, not torch: a labeling process (every step process
of the multiprocess executor too) then never imports torch (~2 s each). The sums run as one float32
matrix product per block, as torch's cdist does (512 points, the lifting config's cap, ~0.5 ms; 3k
~13 ms), and near-ties are settled in float64, so the index is the exact medoid's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.errors import Cm3dError


# float32 sums of a few hundred distances are good to ~1e-6 of their size; candidates within 1e-4 of the
# least are re-summed in float64
NEAR_TIE_RELATIVE = 1e-4


def subsample_indices(num_points: int, max_points: int, *, seed: int = 0) -> NDArray:
    """Deterministic sorted subset of range(num_points) of size min(num_points, max_points).

    The same (num_points, max_points, seed) always give the same indices; a local generator is
    used, never the global RNG.
    """
    if num_points <= max_points:
        return np.arange(num_points)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(num_points, size=max_points, replace=False))


def medoid_index(points: NDArray, *, chunk_rows: int = 1024, max_points: int | None = None, seed: int = 0) -> int:
    """Index (into `points`) of the medoid of an (N, D) point set, D = 2 or 3, metres.

    Args:
        points: (N, D) coordinates, any float dtype; N >= 1.
        chunk_rows: candidate rows per distance block (memory ~ chunk_rows x N x 4 bytes).
        max_points: if N exceeds it, the exact medoid of a deterministic subsample (candidates
            and the sum both over the subsample); None never subsamples.
        seed: seed of the subsample.

    Raises:
        Cm3dError: the set is empty or holds non-finite values.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or len(pts) == 0:
        raise Cm3dError(f"medoid of an empty or non-2D point set (shape {pts.shape})")
    if not np.all(np.isfinite(pts)):
        raise Cm3dError("medoid: points contain NaN or inf")
    if len(pts) == 1:
        return 0
    idx = subsample_indices(len(pts), max_points, seed=seed) if max_points and len(pts) > max_points else None
    sub = pts if idx is None else pts[idx]
    # Centre before casting to float32 so global coordinates (hundreds of metres) keep cm precision.
    centred = (sub - sub.mean(axis=0)).astype(np.float32)
    sums = np.concatenate([_distance_sums(centred[r0:r0 + chunk_rows], centred) for r0 in range(0, len(centred), chunk_rows)])
    best = _exact_among_near_ties(sub, sums, max(1, chunk_rows // 8))
    return best if idx is None else int(idx[best])


def _distance_sums(rows: NDArray, points: NDArray) -> NDArray:
    """Sum of Euclidean distances from each row to every point, through |a|^2 + |b|^2 - 2 a.b (one
    float32 matrix product, as torch's cdist does past 25 rows); rounding can only drive a tiny
    squared distance below zero, so it is clipped there."""
    squared = rows @ (-2.0 * points.T)
    squared += np.einsum("ij,ij->i", rows, rows)[:, None]
    squared += np.einsum("ij,ij->i", points, points)[None, :]
    np.maximum(squared, 0.0, out=squared)
    return np.sqrt(squared, out=squared).sum(axis=1)


def _exact_among_near_ties(points: NDArray, sums: NDArray, chunk_rows: int) -> int:
    """The float64 argmin among the candidates whose float32 sum is within rounding of the least, so
    the answer is the exact medoid (lowest index on a tie) whatever order the float32 sums ran in.

    `chunk_rows` candidates at a time (chunk_rows x N x 3 doubles): a degenerate set, all of it one
    point, makes every point a candidate."""
    near = np.flatnonzero(sums <= sums.min() * (1.0 + NEAR_TIE_RELATIVE))
    if len(near) == 1:
        return int(near[0])
    exact = np.concatenate([np.linalg.norm(points[near[r0:r0 + chunk_rows], None, :] - points[None, :, :], axis=2).sum(axis=1)
                            for r0 in range(0, len(near), chunk_rows)])
    return int(near[np.argmin(exact)])


def medoid_index_dense(points: NDArray) -> int:
    """Reference medoid through the full (N, N) distance matrix (the reference code's way).

    For tests and the benchmark only: memory grows as N^2 (10k points: 400 MB).
    """
    import torch

    pts = np.asarray(points, dtype=np.float64)
    t = torch.from_numpy((pts - pts.mean(axis=0)).astype(np.float32))
    return int(torch.argmin(torch.cdist(t, t).sum(dim=1)))
