"""Helpers over the real nuScenes keyframe: visible ground-truth boxes and their LiDAR pixels."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.boxes import points_in_boxes
from cm3d_pipeline.geometry import transform_points
from cm3d_pipeline.labeling.detectors import CameraView
from cm3d_pipeline.labeling.detectors.oracle import projected_gt_boxes
from cm3d_pipeline.projection import points_to_pixels
from cm3d_pipeline.sensors import Keyframe


def visible_gt(view: CameraView, classes: tuple[str, ...], min_points: int = 5) -> tuple[NDArray, list[str], list[str]]:
    """Projected GT boxes of `classes` with >= min_points LiDAR points, not cut by the image border."""
    boxes, cls, tracks = projected_gt_boxes(view, min_lidar_points=min_points)
    w, h = view.size
    keep = [i for i, c in enumerate(cls) if c in classes and boxes[i, 0] > 0 and boxes[i, 2] < w and boxes[i, 3] < h]
    return boxes[keep], [cls[i] for i in keep], [tracks[i] for i in keep]


def object_pixels(frame: Keyframe, view: CameraView, track_id: str) -> NDArray:
    """(M, 2) int pixels of the keyframe's LiDAR points inside a GT object's 3D box, in the view."""
    a = frame.annotations.to_pydict()
    i = a["track_id"].index(track_id)
    pts = transform_points(frame.sweep.T_global_from_ego @ frame.T_ego_from_lidar, frame.sweep.points[:, :3])
    inside = points_in_boxes(pts, np.array([a["x"][i], a["y"][i], a["z"][i]]),
                             np.array([a["length"][i], a["width"][i], a["height"][i]]), np.array([a["yaw"][i]]))[0]
    uv, _, vis = points_to_pixels(pts[inside], view.info, view.T_global_from_ego, min_depth_m=2.3)
    return np.floor(uv[vis]).astype(int)
