"""Topic, frame and metadata names of the cm3d sensor-log format (docs/sensor-log-format.md)."""

from __future__ import annotations

FORMAT_VERSION = "1"

TF = "/tf"
LANES = "/map/lanes"
ANNOTATIONS = "/annotations"

MAP_FRAME = "map"
EGO_FRAME = "ego"
LIDAR_NAME = "LIDAR_TOP"
LIDAR = "/" + LIDAR_NAME

SCENE_METADATA = "scene"
KEYFRAMES_METADATA = "keyframes"
SWEEPS_METADATA = "sweeps"

MCAP_MAGIC = b"\x89MCAP0\r\n"


def image_topic(camera: str) -> str:
    """Topic of a camera's compressed images, e.g. /CAM_FRONT/image."""
    return f"/{camera}/image"


def camera_info_topic(camera: str) -> str:
    """Topic of a camera's calibration, e.g. /CAM_FRONT/camera_info."""
    return f"/{camera}/camera_info"


def instances_topic(camera: str) -> str:
    """Topic of a camera's per-pixel instance ids (16-bit PNG; synthetic logs only)."""
    return f"/{camera}/instances"
