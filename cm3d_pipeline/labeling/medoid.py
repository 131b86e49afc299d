"""Exact medoid of a point set in bounded memory, with deterministic subsampling above a cap.

The medoid is argmin over points x of sum over points p of ||p - x|| (METHOD.md, Cuboid). The
full N x N distance matrix is never allocated: rows are processed `chunk_rows` at a time, so
memory stays near chunk_rows x N floats (RECIPES.md: 1,024 rows, 3k points ~11 ms on one core).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.errors import Cm3dError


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
    import torch  # here, not at the top: the code location (daemon, webserver, step processes) loads without it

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
    t = torch.from_numpy((sub - sub.mean(axis=0)).astype(np.float32))
    if len(t) <= chunk_rows:  # one block: the same cdist and sum as the loop below
        with _one_thread():
            best = int(torch.argmin(torch.cdist(t, t).sum(dim=1)))
    else:
        sums = torch.empty(len(t), dtype=torch.float32)
        for r0 in range(0, len(t), chunk_rows):
            block = t[r0:r0 + chunk_rows]
            sums[r0:r0 + len(block)] = torch.cdist(block, t).sum(dim=1)
        best = int(torch.argmin(sums))
    return best if idx is None else int(idx[best])


@contextmanager
def _one_thread() -> Iterator[None]:
    """Run torch ops on one thread, then restore the process's setting.

    A single block (the 512-point cap of the lifting config) is 3-4x faster on one thread than on
    two (thread wake-up costs more than the block: 512 points 0.5 against 0.75 ms alone, and 4x in
    a labeling run, where the idle thread spins against numpy); from ~4k points two threads win.
    """
    import torch

    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def medoid_index_dense(points: NDArray) -> int:
    """Reference medoid through the full (N, N) distance matrix (the reference code's way).

    For tests and the benchmark only: memory grows as N^2 (10k points: 400 MB).
    """
    import torch

    pts = np.asarray(points, dtype=np.float64)
    t = torch.from_numpy((pts - pts.mean(axis=0)).astype(np.float32))
    return int(torch.argmin(torch.cdist(t, t).sum(dim=1)))
