"""Lane-heading index: lanes discretised into (x, y, yaw) poses with one KD-tree per scene.

METHOD.md (Cuboid, Heading): lanes and lane connectors are discretised at 0.5 m into poses; a
box takes the yaw of the nearest pose to its centre in xy. The tree is built once per scene's
map region (the lanes a log carries), never per object. A lane's yaw is its travel direction;
as a box heading it is ambiguous by 180 degrees.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.sensors.records import Lane


def discretise_lane(points_xyz: NDArray, step_m: float = 0.5) -> NDArray:
    """(M, 3) float64 poses x, y, yaw (rad, travel direction) every step_m along a polyline.

    Args:
        points_xyz: (K, >=2) polyline vertices in the global frame, ordered along travel.
        step_m: arc-length spacing; the last vertex is always included.

    Returns:
        Poses; empty (0, 3) for a polyline with fewer than 2 distinct vertices.
    """
    xy = np.asarray(points_xyz, dtype=np.float64)[:, :2]
    if len(xy) >= 2:
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        xy = xy[np.concatenate([[True], seg > 1e-9])]
    if len(xy) < 2:
        return np.zeros((0, 3))
    d = np.diff(xy, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
    stations = np.append(np.arange(0.0, s[-1], step_m), s[-1])
    seg_idx = np.clip(np.searchsorted(s, stations, side="right") - 1, 0, len(d) - 1)
    x = np.interp(stations, s, xy[:, 0])
    y = np.interp(stations, s, xy[:, 1])
    yaw = np.arctan2(d[seg_idx, 1], d[seg_idx, 0])
    return np.stack([x, y, yaw], axis=1)


@dataclass(frozen=True)
class LaneQuery:
    """Nearest lane pose of each query point.

    Attributes:
        yaw_rad: (B,) lane yaw, NaN where the index is empty.
        distance_m: (B,) xy distance to that pose, inf where the index is empty.
        lane: (B,) index into LaneIndex.lane_ids, -1 where the index is empty.
    """

    yaw_rad: NDArray
    distance_m: NDArray
    lane: NDArray


class LaneIndex:
    """KD-tree over all lane poses of a scene (global frame)."""

    def __init__(self, poses: NDArray, pose_lane: NDArray, lane_ids: Sequence[str]) -> None:
        """Prefer `LaneIndex.build`. poses (M, 3) x, y, yaw; pose_lane (M,) index into lane_ids."""
        self.poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        self.pose_lane = np.asarray(pose_lane, dtype=np.int64)
        self.lane_ids = tuple(lane_ids)
        from scipy.spatial import cKDTree  # here: scipy.spatial is ~0.25 s of the code location's load

        self._tree = cKDTree(self.poses[:, :2]) if len(self.poses) else None

    @classmethod
    def build(cls, lanes: Sequence[Lane], step_m: float = 0.5) -> "LaneIndex":
        """Discretise every lane and lane connector at step_m and index them (once per scene)."""
        per_lane = [discretise_lane(lane.points_xyz, step_m) for lane in lanes]
        if not per_lane or sum(len(p) for p in per_lane) == 0:
            return cls(np.zeros((0, 3)), np.zeros(0, np.int64), [lane.lane_id for lane in lanes])
        owner = np.concatenate([np.full(len(p), i) for i, p in enumerate(per_lane)])
        return cls(np.concatenate(per_lane), owner, [lane.lane_id for lane in lanes])

    def __len__(self) -> int:
        return len(self.poses)

    def query(self, xy: NDArray) -> LaneQuery:
        """Nearest pose of each (B, 2) global xy point."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self._tree is None or len(xy) == 0:
            n = len(xy)
            return LaneQuery(np.full(n, np.nan), np.full(n, np.inf), np.full(n, -1, np.int64))
        dist, idx = self._tree.query(xy)
        return LaneQuery(self.poses[idx, 2], dist, self.pose_lane[idx])


def nearest_lane_yaw_bruteforce(lanes: Sequence[Lane], xy: NDArray, step_m: float = 0.5) -> tuple[NDArray, NDArray]:
    """Reference way (benchmark only): discretise the whole map now and scan every pose.

    Returns:
        (B,) yaw and (B,) distance; NaN / inf when there are no lanes.
    """
    poses = [discretise_lane(lane.points_xyz, step_m) for lane in lanes]
    allp = np.concatenate(poses) if poses else np.zeros((0, 3))
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(allp) == 0:
        return np.full(len(xy), np.nan), np.full(len(xy), np.inf)
    d2 = ((xy[:, None, :] - allp[None, :, :2]) ** 2).sum(-1)
    j = d2.argmin(axis=1)
    return allp[j, 2], np.sqrt(d2[np.arange(len(xy)), j])
