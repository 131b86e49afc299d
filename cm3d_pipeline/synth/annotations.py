"""Ground-truth boxes of a keyframe (BOX_SCHEMA, global frame) with exact LiDAR point counts.

`num_points` counts the keyframe sweep's points inside each annotated box, computed the way
a reader of the log computes it: the float32 points as stored, moved to the global frame with
the poses as they come back from the log (their quaternions), tested with
`cm3d_pipeline.boxes.points_in_boxes` against the boxes as stored (yaw through its quaternion):
    T = T_global_from_ego @ T_ego_from_lidar            (both as read back)
    n = points_in_boxes(transform_points(T, points.astype(float64)), centre, lwh, yaw).sum(1)
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.boxes import boxes_table, points_in_boxes
from cm3d_pipeline.geometry import make_transform, matrix_to_quat, quat_to_yaw, transform_points, wrap_angle, yaw_to_quat
from cm3d_pipeline.synth.world import SyntheticScene


def as_stored_transform(T: NDArray) -> NDArray:
    """A 4x4 rigid transform after the round trip through the log's quaternion representation."""
    T = np.asarray(T, dtype=np.float64)
    return make_transform(matrix_to_quat(T[:3, :3]), T[:3, 3])


def as_stored_yaw(yaw_rad: NDArray) -> NDArray:
    """Yaws after the round trip through the log's quaternion representation."""
    return np.array([quat_to_yaw(yaw_to_quat(float(y))) for y in np.asarray(yaw_rad).reshape(-1)])


def count_points(points_lidar: NDArray, T_global_from_ego: NDArray, T_ego_from_lidar: NDArray, centre: NDArray,
                 size: NDArray, yaw: NDArray) -> NDArray:
    """(B,) number of sweep points inside each box, as a reader of the log computes it (module docstring).

    Args:
        points_lidar: (N, 3+) float32 sweep points in the LiDAR frame.
        T_global_from_ego, T_ego_from_lidar: (4, 4) poses (before the round trip; it is applied here).
        centre, size, yaw: boxes (B, 3), (B, 3), (B,) in the global frame.
    """
    T = as_stored_transform(T_global_from_ego) @ as_stored_transform(T_ego_from_lidar)
    pts = transform_points(T, np.asarray(points_lidar, dtype=np.float32)[:, :3].astype(np.float64))
    centre, size, yaw = (np.asarray(a, dtype=np.float64) for a in (centre, size, as_stored_yaw(yaw)))
    counts = np.zeros(len(centre), dtype=np.int64)
    for b in range(len(centre)):
        # points_in_boxes decides; the bounding-circle prefilter only keeps its (B, N) arrays small
        reach = 0.5 * float(np.hypot(size[b, 0], size[b, 1])) + 1e-3
        near = np.nonzero(np.sum((pts[:, :2] - centre[b, :2]) ** 2, axis=1) <= reach * reach)[0]
        counts[b] = int(points_in_boxes(pts[near], centre[b:b + 1], size[b:b + 1], yaw[b:b + 1]).sum())
    return counts


def keyframe_annotations(scene: SyntheticScene, frame: int, timestamp_ns: int, points_lidar: NDArray,
                         T_global_from_ego: NDArray, T_ego_from_lidar: NDArray) -> pa.Table:
    """Every track's annotated box at a keyframe, as a BOX_SCHEMA table (global frame).

    Args:
        scene: the world.
        frame: keyframe index.
        timestamp_ns: the keyframe's LiDAR timestamp.
        points_lidar: (N, 4) float32 keyframe sweep (LiDAR frame), for num_points.
        T_global_from_ego, T_ego_from_lidar: (4, 4) poses of that sweep.
    """
    boxes = scene.object_boxes(timestamp_ns)
    velocity = scene.object_velocities(timestamp_ns)
    yaw = np.asarray(wrap_angle(boxes.yaw), dtype=np.float64)
    n = len(scene.tracks)
    counts = count_points(points_lidar, T_global_from_ego, T_ego_from_lidar, boxes.centre, boxes.size, yaw) if n else np.zeros(0)
    return boxes_table({
        "scene": scene.name, "frame": frame, "timestamp": int(timestamp_ns),
        "class": [t.cls for t in scene.tracks], "score": 1.0,
        "x": boxes.centre[:, 0], "y": boxes.centre[:, 1], "z": boxes.centre[:, 2],
        "length": boxes.size[:, 0], "width": boxes.size[:, 1], "height": boxes.size[:, 2], "yaw": yaw,
        "vx": velocity[:, 0] if n else np.zeros(0), "vy": velocity[:, 1] if n else np.zeros(0),
        "source": "ground_truth", "track_id": [t.track_id for t in scene.tracks], "heading_source": "ground_truth",
        "num_points": np.asarray(counts, dtype=np.int64), "attribute": [t.attribute for t in scene.tracks],
    })
