"""The sensor rig on the ego: camera calibrations (pinhole, no distortion) and the LiDAR's ego-body box."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.geometry import make_transform, yaw_to_quat
from cm3d_pipeline.sensors.records import CameraInfo
from cm3d_pipeline.synth.config import CameraConfig
from cm3d_pipeline.synth.profiles import EGO_BODY
from cm3d_pipeline.synth.world import BoxArrays

# camera axes (x right, y down, z forward) expressed in the ego frame of a camera looking along ego +x
R_EGO_FROM_CAMERA_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

# The ego's cabin, seen by the LiDAR from above: (x, y) centre in the ego frame, size (l, w, h).
EGO_CABIN_CENTRE_XY_M = (0.9, 0.0)
EGO_CABIN_SIZE_M = (1.6, 1.3, 1.4)


def camera_infos(cfg: CameraConfig) -> list[CameraInfo]:
    """Calibration of every camera of the rig at the configured image size.

    The principal point is the image centre; the focal length is `focal_ratio x width`, so
    a smaller image keeps the field of view (like scaling nuScenes' 1600x900 intrinsics).
    """
    out = []
    w, h = cfg.image_width, cfg.image_height
    for mount in cfg.rig:
        f = cfg.focal_px(mount)
        K = np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])
        R_yaw = make_transform(yaw_to_quat(math.radians(mount.yaw_deg)), np.zeros(3))[:3, :3]
        T = make_transform(R_yaw @ R_EGO_FROM_CAMERA_FORWARD, np.array([mount.x_m, mount.y_m, mount.z_m]))
        out.append(CameraInfo(mount.name, w, h, K, T))
    return out


def ego_body_box(T_global_from_ego: NDArray) -> BoxArrays:
    """The ego's cabin as one surface box at an ego pose (instance 0, never annotated)."""
    l, w, h = EGO_CABIN_SIZE_M
    centre = T_global_from_ego[:3, :3] @ np.array([*EGO_CABIN_CENTRE_XY_M, h / 2]) + T_global_from_ego[:3, 3]
    yaw = math.atan2(T_global_from_ego[1, 0], T_global_from_ego[0, 0])
    return BoxArrays(centre[None], np.array([[l, w, h]]), np.array([yaw]), np.zeros(1, dtype=np.int64),
                     np.array([EGO_BODY.intensity]), np.array([EGO_BODY.colour_bgr], dtype=np.uint8))
