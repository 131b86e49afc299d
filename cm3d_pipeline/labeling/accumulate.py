"""Multi-sweep LiDAR accumulation into the keyframe's LiDAR frame (METHOD.md, LiDAR accumulation).

Output layout (the `lidar_sweeps` asset): (N, 5) float32 columns x, y, z (metres, the
keyframe's LiDAR frame), intensity, time lag in seconds (t_keyframe - t_sweep: positive for
past sweeps, negative for future ones, 0 for the keyframe's own points).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.geometry import invert_transform
from cm3d_pipeline.sensors.records import LidarSweep

if TYPE_CHECKING:
    from cm3d_pipeline.labeling.config import SweepConfig
    from cm3d_pipeline.sensors.reader import SceneLog

POINT_COLUMNS = ("x", "y", "z", "intensity", "time_lag_s")


def accumulate_sweeps(sweeps: Sequence[LidarSweep], T_ego_from_lidar: NDArray, *, ego_radius_m: float = 1.5) -> NDArray:
    """Move sweeps into the first sweep's LiDAR frame, each with its own ego pose.

    Args:
        sweeps: the keyframe's sweep first, then its neighbours (SceneLog.sweeps order). Each
            sweep's points are (N_i, 4) float32 in the LiDAR frame at its own time.
        T_ego_from_lidar: (4, 4) static LiDAR extrinsics.
        ego_radius_m: a point with |x| < r and |y| < r in its own sweep's sensor frame is the ego
            body and is dropped (0 keeps everything).

    Returns:
        (N, 5) float32: x, y, z in the keyframe's LiDAR frame, intensity, time lag (s).

    Raises:
        Cm3dError: no sweeps given, or a sweep's points are not (N, >=4).
    """
    if not sweeps:
        raise Cm3dError("accumulate_sweeps: no sweeps given (expected the keyframe's sweep first)")
    T_lidar = np.asarray(T_ego_from_lidar, dtype=np.float64)
    T_key_from_global = invert_transform(np.asarray(sweeps[0].T_global_from_ego) @ T_lidar)
    t0 = sweeps[0].timestamp_ns
    parts = []
    for sweep in sweeps:
        pts = np.asarray(sweep.points)
        if pts.ndim != 2 or pts.shape[1] < 4:
            raise Cm3dError(f"sweep at {sweep.timestamp_ns} ns: points must be (N, >=4), got {pts.shape}")
        keep = ~((np.abs(pts[:, 0]) < ego_radius_m) & (np.abs(pts[:, 1]) < ego_radius_m))
        pts = pts[keep]
        T = T_key_from_global @ np.asarray(sweep.T_global_from_ego) @ T_lidar
        out = np.empty((len(pts), 5), dtype=np.float32)
        out[:, :3] = pts[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        out[:, 3] = pts[:, 3]
        out[:, 4] = (t0 - sweep.timestamp_ns) * 1e-9
        parts.append(out)
    return np.concatenate(parts, axis=0)


def keyframe_points(log: "SceneLog", index: int, config: "SweepConfig") -> NDArray:
    """The `lidar_sweeps` points of keyframe `index`: its sweeps as `config` says (count, direction,
    max lag) accumulated into its LiDAR frame, (N, 5) float32 as accumulate_sweeps returns them."""
    sweeps = log.sweeps(index, config.effective_num_sweeps, config.direction, max_lag_s=config.max_lag_s)
    return accumulate_sweeps(sweeps, log.T_ego_from_lidar, ego_radius_m=config.ego_radius_m)


def sweeps_accumulated(log: "SceneLog", config: "SweepConfig") -> int:
    """The most sweeps `keyframe_points` accumulates at any keyframe of the log (1: the keyframes alone),
    from the log's metadata (no sweep is read)."""
    return max((len(log.sweep_times(i, config.effective_num_sweeps, config.direction, config.max_lag_s))
                for i in range(log.num_keyframes)), default=1)


def lidar_to_global(points_lidar: NDArray, T_global_from_lidar: NDArray) -> NDArray:
    """(N, 3) float64 global xyz of (N, >=3) points in a LiDAR frame."""
    T = np.asarray(T_global_from_lidar, dtype=np.float64)
    return np.asarray(points_lidar[:, :3], dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
