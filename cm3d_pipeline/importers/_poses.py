"""A time series of ego poses with lookup by timestamp (exact, else interpolated)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.errors import DatasetError
from cm3d_pipeline.importers._common import quats_to_matrices


class PoseTable:
    """Poses T_parent_from_child at increasing timestamps.

    Args:
        timestamps_ns: (N,) int64, any order, unique.
        q_wxyz: (N, 4) scalar-first rotation quaternions.
        translation: (N, 3) metres.
        source: the file the poses came from (named in errors).
        max_gap_ns: how far outside the covered time range a lookup may lie and still be
            answered (with the first or last pose).
    """

    def __init__(self, timestamps_ns: NDArray, q_wxyz: NDArray, translation: NDArray, *,
                 source: str | Path, max_gap_ns: int = 50_000_000) -> None:
        order = np.argsort(np.asarray(timestamps_ns, dtype=np.int64))
        self.times = np.asarray(timestamps_ns, dtype=np.int64)[order]
        if len(self.times) == 0:
            raise DatasetError(source, "the pose table is empty")
        if np.any(np.diff(self.times) == 0):
            raise DatasetError(source, "the pose table repeats a timestamp")
        q = np.asarray(q_wxyz, dtype=np.float64)[order]
        self.q = q / np.linalg.norm(q, axis=1, keepdims=True)
        self.t = np.asarray(translation, dtype=np.float64)[order]
        self.source = str(source)
        self.max_gap_ns = int(max_gap_ns)

    def at(self, timestamps_ns: NDArray | int) -> NDArray:
        """Poses (M, 4, 4) (or (4, 4) for a scalar timestamp), slerp/lerp between neighbours.

        Raises:
            DatasetError: a timestamp lies more than max_gap_ns outside the table.
        """
        scalar = np.ndim(timestamps_ns) == 0
        ts = np.atleast_1d(np.asarray(timestamps_ns, dtype=np.int64))
        outside = (ts < self.times[0] - self.max_gap_ns) | (ts > self.times[-1] + self.max_gap_ns)
        if outside.any():
            raise DatasetError(self.source, f"no ego pose near {int(ts[outside][0])} ns "
                               f"(poses cover {int(self.times[0])}..{int(self.times[-1])} ns)")
        hi = np.clip(np.searchsorted(self.times, ts), 1, len(self.times) - 1) if len(self.times) > 1 else np.zeros_like(ts)
        lo = np.maximum(hi - 1, 0)
        span = (self.times[hi] - self.times[lo]).astype(np.float64)
        frac = np.where(span > 0, (ts - self.times[lo]) / np.where(span > 0, span, 1.0), 0.0)
        frac = np.clip(frac, 0.0, 1.0)
        q = _slerp(self.q[lo], self.q[hi], frac)
        T = np.tile(np.eye(4), (len(ts), 1, 1))
        T[:, :3, :3] = quats_to_matrices(q)
        T[:, :3, 3] = self.t[lo] + frac[:, None] * (self.t[hi] - self.t[lo])
        return T[0] if scalar else T


def _slerp(q0: NDArray, q1: NDArray, frac: NDArray) -> NDArray:
    """Row-wise spherical interpolation of scalar-first unit quaternions."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    sin_theta = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - frac, np.sin((1.0 - frac) * theta) / sin_theta)
    w1 = np.where(small, frac, np.sin(frac * theta) / sin_theta)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)
