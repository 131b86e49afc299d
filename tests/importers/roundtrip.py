"""Checks shared by the importer round-trip tests: points in read-back boxes, camera projection."""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.boxes import points_in_boxes
from cm3d_pipeline.geometry import invert_transform, transform_points
from cm3d_pipeline.sensors.records import Keyframe


def box_arrays(frame: Keyframe) -> tuple[NDArray, NDArray, NDArray]:
    """Global centres (B, 3), [l, w, h] (B, 3) and yaws (B,) of a keyframe's annotations."""
    ann = frame.annotations.to_pydict()
    centre = np.stack([ann["x"], ann["y"], ann["z"]], 1) if ann["x"] else np.zeros((0, 3))
    lwh = np.stack([ann["length"], ann["width"], ann["height"]], 1) if ann["x"] else np.zeros((0, 3))
    return centre, lwh, np.asarray(ann["yaw"], dtype=np.float64)


def boxes_in_lidar(frame: Keyframe) -> tuple[NDArray, NDArray, NDArray]:
    """The keyframe's global boxes moved into its LiDAR frame with the read-back pose and
    extrinsics; the yaw is the heading of the box x axis in that frame (as mmdet3d computes it)."""
    centre, lwh, yaw = box_arrays(frame)
    T_lidar_from_global = invert_transform(frame.sweep.T_global_from_ego @ frame.T_ego_from_lidar)
    centre_lidar = transform_points(T_lidar_from_global, centre)
    heading = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], 1) @ T_lidar_from_global[:3, :3].T
    return centre_lidar, lwh, np.arctan2(heading[:, 1], heading[:, 0])


def point_counts(frame: Keyframe, upright_in: Literal["global", "lidar"]) -> NDArray:
    """Read-back sweep points inside each read-back box, (B,) int.

    upright_in says in which frame the dataset's boxes stand upright, i.e. how the dataset
    counted its points: nuScenes boxes are upright in the global frame (the box keeps its full
    rotation when moved into the LiDAR frame, equivalent to counting in the global frame);
    Argoverse 2 cuboids are upright in the ego (= LiDAR) frame.
    """
    points = frame.sweep.points[:, :3].astype(np.float64)
    if upright_in == "global":
        points = transform_points(frame.sweep.T_global_from_ego @ frame.T_ego_from_lidar, points)
        centre, lwh, yaw = box_arrays(frame)
    else:
        centre, lwh, yaw = boxes_in_lidar(frame)
    chunks = [points_in_boxes(points, centre[i:i + 8], lwh[i:i + 8], yaw[i:i + 8]).sum(1)  # bounded memory
              for i in range(0, len(centre), 8)]
    return np.concatenate(chunks) if chunks else np.zeros(0, dtype=np.int64)


def agreement(counts: NDArray, expected: NDArray, tolerance: int = 2) -> tuple[float, int, int]:
    """(fraction with |diff| <= tolerance, worst signed diff, index of the worst box)."""
    diff = np.asarray(counts, dtype=np.int64) - np.asarray(expected, dtype=np.int64)
    worst = int(np.argmax(np.abs(diff))) if len(diff) else -1
    return float(np.mean(np.abs(diff) <= tolerance)) if len(diff) else 1.0, int(diff[worst]) if len(diff) else 0, worst


def project_through_log(frame: Keyframe, camera: str, points_lidar: NDArray) -> NDArray:
    """Pixels (N, 2) and depth (N,) of LiDAR-frame points through the log's poses and calibration:
    LiDAR -> ego at the sweep -> global -> ego at the image time -> camera -> K."""
    cam = frame.cameras[camera]
    T_global_from_camera = frame.T_global_from_ego_at_camera[camera] @ cam.T_ego_from_camera
    T_camera_from_lidar = invert_transform(T_global_from_camera) @ frame.sweep.T_global_from_ego @ frame.T_ego_from_lidar
    return pinhole(cam.K, transform_points(T_camera_from_lidar, points_lidar))


def pinhole(K: NDArray, points_camera: NDArray) -> NDArray:
    """(N, 3): u, v (pixels) and depth z (metres) of camera-frame points."""
    uvw = np.asarray(points_camera, dtype=np.float64) @ np.asarray(K, dtype=np.float64).T
    return np.c_[uvw[:, :2] / uvw[:, 2:3], uvw[:, 2]]
