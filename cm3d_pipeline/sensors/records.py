"""Typed records that the sensor-log writer takes and the reader returns (numpy inside)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

SweepDirection = Literal["past", "future"]  # which neighbouring sweeps a keyframe accumulates

LaneKind = Literal["lane", "lane_connector"]


@dataclass(frozen=True)
class CameraInfo:
    """A pinhole camera: intrinsics and its static pose on the ego vehicle.

    Attributes:
        name: camera name, e.g. "CAM_FRONT" (topics are /<name>/...).
        width, height: image size in pixels.
        K: (3, 3) float64 intrinsics for that image size.
        T_ego_from_camera: (4, 4) float64; camera frame is x right, y down, z forward.
    """

    name: str
    width: int
    height: int
    K: NDArray
    T_ego_from_camera: NDArray
    distortion_model: str = ""
    D: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if np.asarray(self.K).shape != (3, 3):
            raise ValueError(f"camera {self.name}: K must be 3x3, got {np.asarray(self.K).shape}")
        if np.asarray(self.T_ego_from_camera).shape != (4, 4):
            raise ValueError(f"camera {self.name}: T_ego_from_camera must be 4x4")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera {self.name}: image size must be positive")


@dataclass(frozen=True)
class LidarSweep:
    """One LiDAR sweep in the sensor frame, with the ego pose at its own timestamp.

    Attributes:
        timestamp_ns: sweep time, integer nanoseconds.
        points: (N, 4) float32 x, y, z (metres, LiDAR frame), intensity.
        ring: (N,) float32 beam index, or None when the dataset has none.
        T_global_from_ego: (4, 4) float64 ego pose at timestamp_ns.
    """

    timestamp_ns: int
    points: NDArray
    T_global_from_ego: NDArray
    ring: NDArray | None = None


@dataclass(frozen=True)
class CameraImage:
    """A compressed camera image as stored; decode with SceneLog.decode_image."""

    camera: str
    timestamp_ns: int
    format: str  # "jpeg" or "png"
    data: bytes


@dataclass(frozen=True)
class Lane:
    """A lane centreline in the global frame, points ordered along the travel direction."""

    lane_id: str
    kind: LaneKind
    points_xyz: NDArray  # (M, 3) float64, M >= 2


@dataclass(frozen=True)
class KeyframeRef:
    """Where a keyframe's data lies in the log: the LiDAR time and each camera's time.

    A camera's timestamp is None when that camera has no image at this keyframe.
    `ego_pose` is the ego pose at the LiDAR time as [x, y, z, qw, qx, qy, qz] (global frame),
    copied from the metadata so that it needs no chunk read; None in logs that lack it.
    """

    index: int
    token: str
    lidar_timestamp_ns: int
    camera_timestamps_ns: dict[str, int | None]
    ego_pose: tuple[float, ...] | None = None


@dataclass(frozen=True)
class SceneInfo:
    """The `scene`, `keyframes` and `sweeps` metadata records of a log."""

    name: str
    dataset: str
    cameras: tuple[str, ...]
    keyframes: tuple[KeyframeRef, ...]
    sweep_timestamps_ns: tuple[int, ...]
    has_annotations: bool
    has_map: bool
    has_instances: bool = False
    format_version: str = "1"
    description: str = ""

    @property
    def keyframes_only(self) -> bool:
        """Whether every sweep the log lists is a keyframe's (an extract without sweep files): its
        "sweeps" are then 0.5 s apart, too far for accumulating them into one frame."""
        keyframe_times = {k.lidar_timestamp_ns for k in self.keyframes}
        return bool(self.sweep_timestamps_ns) and set(self.sweep_timestamps_ns) <= keyframe_times

    @property
    def time_span_ns(self) -> tuple[int, int]:
        """First and last sweep timestamps."""
        if not self.sweep_timestamps_ns:
            return (0, 0)
        return (min(self.sweep_timestamps_ns), max(self.sweep_timestamps_ns))


@dataclass
class Keyframe:
    """Everything a per-frame stage needs about one keyframe.

    Attributes:
        sweep: the keyframe's LiDAR sweep (sensor frame).
        T_ego_from_lidar: (4, 4) static LiDAR extrinsics.
        cameras: calibration of every camera of the scene.
        images: compressed images of the cameras that have one at this keyframe.
        T_global_from_ego_at_camera: ego pose at each image's timestamp.
        annotations: ground-truth boxes (BOX_SCHEMA, global frame), or None when the log has none or
            the reader was asked to leave them out (`SceneLog.keyframe(annotations=False)`).
        instances: per camera, 16-bit PNG bytes of instance ids (synthetic logs), else empty.
    """

    scene: str
    ref: KeyframeRef
    sweep: LidarSweep
    T_ego_from_lidar: NDArray
    cameras: dict[str, CameraInfo]
    images: dict[str, CameraImage] = field(default_factory=dict)
    T_global_from_ego_at_camera: dict[str, NDArray] = field(default_factory=dict)
    annotations: pa.Table | None = None
    instances: dict[str, bytes] = field(default_factory=dict)

    @property
    def index(self) -> int:
        return self.ref.index

    @property
    def timestamp_ns(self) -> int:
        return self.ref.lidar_timestamp_ns
