"""Camera projection: global or LiDAR points into a camera's pixels, with the right poses.

A camera image is taken at its own timestamp, when the ego is elsewhere than at the LiDAR
time; projecting exactly uses the ego pose at the image time (Keyframe.T_global_from_ego_at_camera).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.geometry import invert_transform
from cm3d_pipeline.sensors.records import CameraInfo


def T_camera_from_global(camera: CameraInfo, T_global_from_ego_at_camera: NDArray) -> NDArray:
    """(4, 4) transform taking global points into the camera's optical frame at its image time."""
    return invert_transform(np.asarray(T_global_from_ego_at_camera) @ np.asarray(camera.T_ego_from_camera))


def project_points(points_camera: NDArray, K: NDArray) -> tuple[NDArray, NDArray]:
    """Pixel coordinates (N, 2) and depths (N,) of points (N, 3) in a camera's optical frame.

    Points at depth <= 0 get NaN pixels; callers keep only depth > their minimum.
    """
    pts = np.asarray(points_camera, dtype=np.float64)[:, :3]
    depth = pts[:, 2]
    uvw = pts @ np.asarray(K, dtype=np.float64).T
    uv = np.empty((len(pts), 2))
    with np.errstate(divide="ignore", invalid="ignore"):  # column by column: the same quotients, no strided (N, 2) division
        np.divide(uvw[:, 0], uvw[:, 2], out=uv[:, 0])
        np.divide(uvw[:, 1], uvw[:, 2], out=uv[:, 1])
    behind = depth <= 0
    if behind.any():
        uv[behind] = np.nan
    return uv, depth


def points_to_pixels(
    points_global: NDArray, camera: CameraInfo, T_global_from_ego_at_camera: NDArray, *, min_depth_m: float = 0.0
) -> tuple[NDArray, NDArray, NDArray]:
    """Project global points into a camera image.

    Returns:
        uv (N, 2) float64 pixels (x right, y down; pixel centres at integers + 0.5 convention
        of OpenCV is not applied: u = fx * x / z + cx), depth (N,) metres, and a boolean mask
        (N,) of points with depth > min_depth_m that land inside [0, width) x [0, height).
    """
    T = T_camera_from_global(camera, T_global_from_ego_at_camera)
    pts = np.asarray(points_global, dtype=np.float64)[:, :3]
    cam = pts @ T[:3, :3].T + T[:3, 3]
    uv, depth = project_points(cam, camera.K)
    with np.errstate(invalid="ignore"):
        visible = (depth > min_depth_m) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    return uv, depth, visible
