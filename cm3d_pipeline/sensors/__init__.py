"""Sensor logs: the cm3d MCAP format (docs/sensor-log-format.md), its writer and its reader."""

from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.sensors.records import (
    CameraImage,
    CameraInfo,
    Keyframe,
    KeyframeRef,
    Lane,
    LidarSweep,
    SceneInfo,
)
from cm3d_pipeline.sensors.writer import SceneLogWriter

__all__ = [
    "CameraImage", "CameraInfo", "Keyframe", "KeyframeRef", "Lane", "LidarSweep", "SceneInfo",
    "SceneLog", "SceneLogWriter",
]
