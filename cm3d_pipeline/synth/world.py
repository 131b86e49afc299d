"""The in-memory synthetic world: object tracks with poses over time, static clutter, the ego.

Time: every motion is a function of t in seconds since the scene's first sweep
(`TimingConfig.start_time_ns`). Frames: global (map) unless a name says otherwise; boxes
follow `cm3d_pipeline.boxes` (centre z = box centre, length along the heading, yaw about +z).

Instance ids: track k >= 1 of a scene has `track_id = f"{scene_name}:{k:04d}"` (e.g.
"synth-0000:0007") and is drawn with pixel value k in the 16-bit instance images; 0 is
background (ground, sky, buildings, poles). `instance_of_track` inverts the rule.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.geometry import wrap_angle
from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.polyline import Polyline
from cm3d_pipeline.synth.roads import RoadNetwork

BGR = tuple[int, int, int]


def track_id_for(scene_name: str, instance: int) -> str:
    """The track id of instance `instance` (1..65535) of a scene, e.g. "synth-0000:0007"."""
    if not 1 <= instance <= 65535:
        raise Cm3dError(f"scene {scene_name}: instance {instance} does not fit a 16-bit instance image (1..65535)")
    return f"{scene_name}:{instance:04d}"


def instance_of_track(track_id: str) -> int:
    """The instance-image pixel value of a synthetic track id (inverse of `track_id_for`)."""
    head, sep, tail = str(track_id).rpartition(":")
    if not sep or not tail.isdigit():
        raise Cm3dError(f"track id {track_id!r} is not a synthetic track id of the form '<scene>:<instance>'")
    return int(tail)


@dataclass(frozen=True)
class Motion:
    """Travel along a path: arc length s(t) = s0 + v t + a t^2 / 2 (speed never below 0).

    Attributes:
        path: the path in the global frame.
        s0_m: arc length at t = 0.
        speed_mps: speed at t = 0, m/s.
        accel_mps2: constant acceleration, m/s^2 (the speed is held at 0 once it reaches 0).
        yaw_offset_rad: constant yaw of the body relative to the path tangent.
    """

    path: Polyline
    s0_m: float
    speed_mps: float = 0.0
    accel_mps2: float = 0.0
    yaw_offset_rad: float = 0.0

    def _s_and_speed(self, t_s: NDArray) -> tuple[NDArray, NDArray]:
        t = np.asarray(t_s, dtype=np.float64)
        if self.accel_mps2 < 0 and self.speed_mps > 0:
            t = np.minimum(t, self.speed_mps / -self.accel_mps2)  # stops, then stays
        speed = np.maximum(self.speed_mps + self.accel_mps2 * t, 0.0)
        return self.s0_m + self.speed_mps * t + 0.5 * self.accel_mps2 * t * t, speed

    def pose(self, t_s: NDArray | float) -> tuple[NDArray, NDArray, NDArray]:
        """x, y (m) and yaw (rad, wrapped to [-pi, pi)) at times t_s (any shape)."""
        s, _ = self._s_and_speed(np.asarray(t_s, dtype=np.float64))
        x, y, yaw = self.path.pose_at(s)
        return x, y, np.asarray(wrap_angle(yaw + self.yaw_offset_rad))

    def velocity(self, t_s: NDArray | float) -> tuple[NDArray, NDArray]:
        """Velocity vx, vy (m/s, global frame) along the path tangent at times t_s."""
        s, speed = self._s_and_speed(np.asarray(t_s, dtype=np.float64))
        _, _, yaw = self.path.pose_at(s)
        return speed * np.cos(yaw), speed * np.sin(yaw)


@dataclass(frozen=True)
class Track:
    """One annotated object of the world.

    Attributes:
        instance: instance-image pixel value (>= 1), unique in the scene.
        track_id: `track_id_for(scene, instance)`.
        cls: detection class name.
        size_lwh_m: annotated box size (length, width, height), metres.
        motion: where the box centre is over time (bottom of the box on the ground).
        attribute: nuScenes attribute name ("" for cones and barriers).
        colour_bgr: body colour for the cameras.
        intensity: mean LiDAR intensity of its surface (0-255).
    """

    instance: int
    track_id: str
    cls: str
    size_lwh_m: tuple[float, float, float]
    motion: Motion
    attribute: str
    colour_bgr: BGR
    intensity: float


@dataclass(frozen=True)
class StaticBox:
    """An unlabelled box (building, pole): seen by LiDAR and cameras, never annotated (instance 0)."""

    kind: str
    centre_xyz: tuple[float, float, float]
    size_lwh_m: tuple[float, float, float]
    yaw_rad: float
    colour_bgr: BGR
    intensity: float


@dataclass(frozen=True)
class BoxArrays:
    """Boxes at one instant, as arrays (B boxes), global frame.

    Attributes:
        centre: (B, 3) box centres, m.  size: (B, 3) length, width, height, m.  yaw: (B,) rad.
        instance: (B,) int, instance-image value (0 = unlabelled clutter).
        intensity: (B,) float mean LiDAR intensity.  colour: (B, 3) uint8 BGR.
    """

    centre: NDArray
    size: NDArray
    yaw: NDArray
    instance: NDArray
    intensity: NDArray
    colour: NDArray

    def __len__(self) -> int:
        return len(self.yaw)

    @staticmethod
    def concat(parts: list["BoxArrays"]) -> "BoxArrays":
        """The rows of several BoxArrays, in order."""
        return BoxArrays(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                           ("centre", "size", "yaw", "instance", "intensity", "colour")))


@dataclass(frozen=True)
class SyntheticScene:
    """A generated world: road network, tracks, static clutter and the ego trajectory.

    Attributes:
        name: scene name (also the prefix of every track id).
        seed: the seed it was built from.
        config: the generator configuration.
        network: lanes, connectors and road strips.
        tracks: annotated objects, instance 1..len(tracks) in order.
        statics: unlabelled clutter (buildings, poles).
        ego: the ego's motion along its route (origin on the ground at the rear axle).
        sun_dir: (3,) unit vector toward the sun (camera shading), global frame.
    """

    name: str
    seed: int
    config: SynthConfig
    network: RoadNetwork
    tracks: tuple[Track, ...]
    statics: tuple[StaticBox, ...]
    ego: Motion
    sun_dir: NDArray

    # -- time -----------------------------------------------------------------------------------
    @property
    def sweep_times_ns(self) -> tuple[int, ...]:
        """Timestamp of every sweep, ns."""
        return self.config.timing.sweep_times_ns

    @property
    def keyframe_times_ns(self) -> tuple[int, ...]:
        """LiDAR timestamp of every keyframe, ns."""
        times = self.sweep_times_ns
        return tuple(times[i] for i in self.config.timing.keyframe_sweep_indices)

    def seconds(self, timestamp_ns: int) -> float:
        """Scene time (s since the first sweep) of an absolute timestamp."""
        return (int(timestamp_ns) - self.config.timing.start_time_ns) * 1e-9

    # -- poses ----------------------------------------------------------------------------------
    def ego_pose(self, timestamp_ns: int) -> NDArray:
        """(4, 4) T_global_from_ego at `timestamp_ns` (planar: no pitch or roll, z = 0)."""
        x, y, yaw = self.ego.pose(self.seconds(timestamp_ns))
        c, s = float(np.cos(yaw)), float(np.sin(yaw))
        T = np.eye(4)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:2, 3] = [float(x), float(y)]
        return T

    def object_boxes(self, timestamp_ns: int) -> BoxArrays:
        """Annotated boxes of every track at `timestamp_ns` (global frame)."""
        t = self.seconds(timestamp_ns)
        if not self.tracks:
            return _empty_boxes()
        poses = [tr.motion.pose(t) for tr in self.tracks]
        size = np.array([tr.size_lwh_m for tr in self.tracks], dtype=np.float64)
        centre = np.array([[float(x), float(y), 0.0] for x, y, _ in poses])
        centre[:, 2] = size[:, 2] / 2
        return BoxArrays(centre, size, np.array([float(p[2]) for p in poses]),
                         np.array([tr.instance for tr in self.tracks], dtype=np.int64),
                         np.array([tr.intensity for tr in self.tracks]),
                         np.array([tr.colour_bgr for tr in self.tracks], dtype=np.uint8))

    def object_velocities(self, timestamp_ns: int) -> NDArray:
        """(len(tracks), 2) velocity vx, vy in m/s (global frame) at `timestamp_ns`."""
        t = self.seconds(timestamp_ns)
        return np.array([[float(v) for v in tr.motion.velocity(t)] for tr in self.tracks]).reshape(-1, 2)

    def static_boxes(self) -> BoxArrays:
        """The unlabelled clutter as boxes (instance 0)."""
        if not self.statics:
            return _empty_boxes()
        return BoxArrays(np.array([s.centre_xyz for s in self.statics], dtype=np.float64),
                         np.array([s.size_lwh_m for s in self.statics], dtype=np.float64),
                         np.array([s.yaw_rad for s in self.statics]), np.zeros(len(self.statics), dtype=np.int64),
                         np.array([s.intensity for s in self.statics]),
                         np.array([s.colour_bgr for s in self.statics], dtype=np.uint8))

    def surface_boxes(self, timestamp_ns: int) -> BoxArrays:
        """What sensors see at `timestamp_ns`: objects shrunk to their physical surface, then clutter.

        Each object's annotated box loses `config.annotation_margin_m` on every side and on
        the top; its bottom stays on the ground. Rows: tracks in order, then statics.
        """
        boxes = self.object_boxes(timestamp_ns)
        m = self.config.annotation_margin_m
        size = boxes.size.copy()
        size[:, :2] = np.maximum(size[:, :2] - 2 * m, 0.5 * size[:, :2])
        size[:, 2] = np.maximum(size[:, 2] - m, 0.5 * size[:, 2])
        centre = boxes.centre.copy()
        centre[:, 2] = size[:, 2] / 2
        shrunk = BoxArrays(centre, size, boxes.yaw, boxes.instance, boxes.intensity, boxes.colour)
        return BoxArrays.concat([shrunk, self.static_boxes()])


def _empty_boxes() -> BoxArrays:
    return BoxArrays(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0),
                     np.zeros((0, 3), dtype=np.uint8))
