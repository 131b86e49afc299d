"""Configuration of the synthetic-scene generator: frozen dataclasses with derived values.

`SynthConfig` groups five parts: timing (sweeps and keyframes), LiDAR, cameras, road layout
and population (how many objects of each kind). Every knob has a default that gives a small,
fast scene; `SynthConfig.to_dict()` / `SynthConfig.from_dict()` round-trip through plain JSON
types, and `to_dict()` adds the derived values (sweep times, beam elevations, focal lengths)
under "derived" for run metadata.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline import config_codec
from cm3d_pipeline.errors import ConfigValueError
from cm3d_pipeline.geometry import make_transform, yaw_to_quat


class SynthConfigError(ConfigValueError):
    """A generator setting is out of range; the message names the field and the value."""

    config_name = "synthetic-scene config:"


_require = SynthConfigError.require


@dataclass(frozen=True)
class TimingConfig:
    """When sweeps, keyframes and camera images happen.

    Attributes:
        num_keyframes: keyframes per scene.
        sweep_rate_hz: LiDAR sweeps per second.
        sweeps_per_keyframe: every n-th sweep is a keyframe (nuScenes: 10 Hz sweeps, 2 Hz keyframes).
        extra_sweeps: sweeps written before the first and after the last keyframe, so that
            past or future multi-sweep accumulation works at every keyframe.
        start_time_ns: timestamp of the first sweep, integer nanoseconds.
        camera_stagger_ms: camera i (in rig order) fires i * stagger ms after its keyframe's
            sweep; 0 makes every image exactly synchronous with the keyframe sweep.
    """

    num_keyframes: int = 6
    sweep_rate_hz: float = 10.0
    sweeps_per_keyframe: int = 5
    extra_sweeps: int = 2
    start_time_ns: int = 1_600_000_000_000_000_000
    camera_stagger_ms: float = 0.0

    def __post_init__(self) -> None:
        _require(self.num_keyframes >= 1, "timing.num_keyframes", self.num_keyframes, "must be >= 1")
        _require(0 < self.sweep_rate_hz <= 100, "timing.sweep_rate_hz", self.sweep_rate_hz, "must be in (0, 100]")
        _require(self.sweeps_per_keyframe >= 1, "timing.sweeps_per_keyframe", self.sweeps_per_keyframe, "must be >= 1")
        _require(self.extra_sweeps >= 0, "timing.extra_sweeps", self.extra_sweeps, "must be >= 0")
        _require(self.start_time_ns >= 0, "timing.start_time_ns", self.start_time_ns, "must be >= 0")
        _require(self.camera_stagger_ms >= 0, "timing.camera_stagger_ms", self.camera_stagger_ms, "must be >= 0")

    @property
    def sweep_period_ns(self) -> int:
        """Time between sweeps, ns."""
        return int(round(1e9 / self.sweep_rate_hz))

    @property
    def num_sweeps(self) -> int:
        """Sweeps per scene, extra sweeps included."""
        return (self.num_keyframes - 1) * self.sweeps_per_keyframe + 1 + 2 * self.extra_sweeps

    @property
    def keyframe_sweep_indices(self) -> tuple[int, ...]:
        """Index into the sweep list of each keyframe's sweep."""
        return tuple(self.extra_sweeps + k * self.sweeps_per_keyframe for k in range(self.num_keyframes))

    @property
    def sweep_times_ns(self) -> tuple[int, ...]:
        """Timestamp of every sweep, ns, increasing."""
        return tuple(self.start_time_ns + i * self.sweep_period_ns for i in range(self.num_sweeps))

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sweep, seconds."""
        return (self.num_sweeps - 1) * self.sweep_period_ns * 1e-9

    def camera_offset_ns(self, camera_index: int) -> int:
        """Delay of camera `camera_index` (rig order) after its keyframe sweep, ns."""
        return int(round(camera_index * self.camera_stagger_ms * 1e6))


@dataclass(frozen=True)
class LidarConfig:
    """A spinning multi-beam LiDAR on the ego roof (defaults: a nuScenes-like HDL-32E).

    Attributes:
        num_beams: beams, spread evenly in elevation from elevation_min_deg to elevation_max_deg.
        azimuth_steps: rays per beam and revolution.
        max_range_m, min_range_m: returns outside [min, max] are dropped (no point).
        range_noise_std_m: Gaussian range noise, truncated at 3 sigma.
        intensity_noise: relative (log-normal) intensity noise per point.
        mount_xyz_m: LiDAR position in the ego frame (x forward, y left, z up, origin on the ground).
        mount_yaw_deg: LiDAR yaw in the ego frame; -90 like nuScenes (LiDAR x points to the ego's right).
        ego_body: the ego's own cabin occludes low rays near the car (points closer than
            min_range_m are dropped, like a real sensor's blind zone).
    """

    num_beams: int = 32
    elevation_min_deg: float = -30.0
    elevation_max_deg: float = 10.0
    azimuth_steps: int = 1080
    max_range_m: float = 70.0
    min_range_m: float = 1.0
    range_noise_std_m: float = 0.012
    intensity_noise: float = 0.15
    mount_xyz_m: tuple[float, float, float] = (0.94, 0.0, 1.84)
    mount_yaw_deg: float = -90.0
    ego_body: bool = True

    def __post_init__(self) -> None:
        _require(1 <= self.num_beams <= 256, "lidar.num_beams", self.num_beams, "must be in [1, 256]")
        _require(self.elevation_min_deg < self.elevation_max_deg and -90 < self.elevation_min_deg and self.elevation_max_deg < 90,
                 "lidar.elevation_min_deg", (self.elevation_min_deg, self.elevation_max_deg), "need -90 < min < max < 90")
        _require(16 <= self.azimuth_steps <= 8192, "lidar.azimuth_steps", self.azimuth_steps, "must be in [16, 8192]")
        _require(0 <= self.min_range_m < self.max_range_m, "lidar.max_range_m", (self.min_range_m, self.max_range_m),
                 "need 0 <= min_range_m < max_range_m")
        _require(self.range_noise_std_m >= 0, "lidar.range_noise_std_m", self.range_noise_std_m, "must be >= 0")
        _require(self.intensity_noise >= 0, "lidar.intensity_noise", self.intensity_noise, "must be >= 0")
        _require(self.mount_xyz_m[2] > 0.3, "lidar.mount_xyz_m", self.mount_xyz_m, "the sensor must be above the ground")

    @property
    def elevations_rad(self) -> NDArray:
        """(num_beams,) beam elevation angles in radians, ring 0 = lowest beam."""
        return np.radians(np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.num_beams))

    @property
    def azimuth_step_rad(self) -> float:
        """Angle between neighbouring rays of one beam, radians."""
        return 2 * math.pi / self.azimuth_steps

    @property
    def T_ego_from_lidar(self) -> NDArray:
        """(4, 4) LiDAR extrinsics."""
        return make_transform(yaw_to_quat(math.radians(self.mount_yaw_deg)), np.asarray(self.mount_xyz_m, dtype=np.float64))


@dataclass(frozen=True)
class CameraMount:
    """One camera of the rig: position in the ego frame (m), yaw (deg, +left), focal length / image width."""

    name: str
    x_m: float
    y_m: float
    z_m: float
    yaw_deg: float
    focal_ratio: float


NUSCENES_RIG: tuple[CameraMount, ...] = (
    CameraMount("CAM_FRONT", 1.70, 0.02, 1.51, 0.0, 1266.4 / 1600),
    CameraMount("CAM_FRONT_RIGHT", 1.55, -0.49, 1.50, -55.0, 1260.8 / 1600),
    CameraMount("CAM_FRONT_LEFT", 1.52, 0.49, 1.51, 55.0, 1272.6 / 1600),
    CameraMount("CAM_BACK", 0.03, 0.00, 1.57, 180.0, 809.2 / 1600),
    CameraMount("CAM_BACK_LEFT", 1.04, 0.81, 1.56, 110.0, 1256.7 / 1600),
    CameraMount("CAM_BACK_RIGHT", 1.04, -0.81, 1.56, -110.0, 1259.5 / 1600),
)
"""The nuScenes camera layout (positions and focal lengths rounded from the calibration of scene-0061)."""


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole cameras (no distortion) and their rendering.

    Attributes:
        image_width, image_height: image size in pixels (focal lengths scale with the width).
        rig: the cameras; defaults to the nuScenes layout.
        jpeg_quality: JPEG quality of the colour images (0-100).
        near_m: faces are clipped to camera depth z > near_m before projection.
        far_m: nothing farther than this is drawn (sky / haze instead).
    """

    image_width: int = 800
    image_height: int = 450
    rig: tuple[CameraMount, ...] = NUSCENES_RIG
    jpeg_quality: int = 90
    near_m: float = 0.1
    far_m: float = 250.0

    def __post_init__(self) -> None:
        _require(16 <= self.image_width <= 4096, "camera.image_width", self.image_width, "must be in [16, 4096]")
        _require(16 <= self.image_height <= 4096, "camera.image_height", self.image_height, "must be in [16, 4096]")
        _require(len(self.rig) >= 1, "camera.rig", len(self.rig), "needs at least one camera")
        _require(len({m.name for m in self.rig}) == len(self.rig), "camera.rig", [m.name for m in self.rig], "names must be unique")
        _require(1 <= self.jpeg_quality <= 100, "camera.jpeg_quality", self.jpeg_quality, "must be in [1, 100]")
        _require(0 < self.near_m < self.far_m, "camera.near_m", (self.near_m, self.far_m), "need 0 < near_m < far_m")

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Names of the rig's cameras, in rig order."""
        return tuple(m.name for m in self.rig)

    def focal_px(self, mount: CameraMount) -> float:
        """Focal length in pixels of `mount` at this image width."""
        return mount.focal_ratio * self.image_width


@dataclass(frozen=True)
class RoadConfig:
    """The road network: a gently curved two-way main road crossed by a straight road at a junction.

    Attributes:
        lane_width_m: width of a driving lane.
        lanes_per_direction: driving lanes per direction on both roads.
        parking_width_m: kerb-side parking strip on each side of the main road.
        sidewalk_width_m: sidewalk beyond the kerb.
        main_half_length_m, cross_half_length_m: road extents from the junction centre.
        max_curvature_per_m: the main road's constant curvature is drawn from +-this (1/radius).
        lane_point_spacing_m: spacing of the written lane centreline points.
        buildings, poles: unlabelled static clutter (facades beyond the sidewalks, street poles).
        pole_spacing_m: distance between street poles along a sidewalk.
    """

    lane_width_m: float = 3.5
    lanes_per_direction: int = 2
    parking_width_m: float = 2.5
    sidewalk_width_m: float = 3.0
    main_half_length_m: float = 110.0
    cross_half_length_m: float = 70.0
    max_curvature_per_m: float = 1.0 / 400.0
    lane_point_spacing_m: float = 0.5
    buildings: bool = True
    poles: bool = True
    pole_spacing_m: float = 24.0

    def __post_init__(self) -> None:
        _require(2.5 <= self.lane_width_m <= 5.0, "road.lane_width_m", self.lane_width_m, "must be in [2.5, 5]")
        _require(1 <= self.lanes_per_direction <= 4, "road.lanes_per_direction", self.lanes_per_direction, "must be in [1, 4]")
        _require(self.parking_width_m >= 2.2, "road.parking_width_m", self.parking_width_m, "must be >= 2.2 (parked cars)")
        _require(self.sidewalk_width_m >= 2.0, "road.sidewalk_width_m", self.sidewalk_width_m, "must be >= 2")
        _require(self.main_half_length_m >= 60 and self.cross_half_length_m >= 40, "road.main_half_length_m",
                 (self.main_half_length_m, self.cross_half_length_m), "need main >= 60 m and cross >= 40 m")
        _require(0 <= self.max_curvature_per_m <= 1 / 150, "road.max_curvature_per_m", self.max_curvature_per_m,
                 "must be in [0, 1/150]")
        _require(0.1 <= self.lane_point_spacing_m <= 2.0, "road.lane_point_spacing_m", self.lane_point_spacing_m, "must be in [0.1, 2]")
        _require(self.pole_spacing_m >= 5, "road.pole_spacing_m", self.pole_spacing_m, "must be >= 5")

    @property
    def carriageway_half_width_m(self) -> float:
        """Driving lanes of one direction, from the centreline to the parking strip."""
        return self.lanes_per_direction * self.lane_width_m

    @property
    def kerb_offset_m(self) -> float:
        """Lateral offset of the main road's kerb (end of the parking strip) from its centreline."""
        return self.carriageway_half_width_m + self.parking_width_m


@dataclass(frozen=True)
class PopulationConfig:
    """How many objects of each kind the world holds (placement may fall short where space runs out).

    Attributes:
        moving_cars, stopped_cars, parked_cars: cars driving on lanes, queued at the junction,
            parked at the kerb.
        trucks, buses: moving or queued heavy vehicles; trailers: each pulled by an extra truck.
        construction_vehicles, traffic_cones, barriers: the road-works zone.
        pedestrians, walking_fraction: pedestrians on the sidewalks; the fraction that walks.
        motorcycles, bicycles, ridden_fraction: two-wheelers; ridden ones move on the road,
            the others are parked.
        size_spread: relative (log-normal) standard deviation of object sizes around the class mean.
        heading_noise_deg: standard deviation of a vehicle's yaw about its lane's heading.
        lateral_noise_m: standard deviation of a vehicle's offset from its lane centre.
        placement_radius_m: objects are placed within this distance of the ego's path.
        min_gap_m: minimum clearance between any two boxes at any sweep time.
        max_tries: random placement attempts per object before giving up on it.
    """

    moving_cars: int = 6
    stopped_cars: int = 3
    parked_cars: int = 5
    trucks: int = 2
    buses: int = 1
    trailers: int = 1
    construction_vehicles: int = 1
    pedestrians: int = 10
    walking_fraction: float = 0.6
    motorcycles: int = 2
    bicycles: int = 3
    ridden_fraction: float = 0.5
    traffic_cones: int = 8
    barriers: int = 4
    size_spread: float = 0.06
    heading_noise_deg: float = 1.5
    lateral_noise_m: float = 0.15
    placement_radius_m: float = 45.0
    min_gap_m: float = 0.3
    max_tries: int = 40

    def __post_init__(self) -> None:
        counts = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.type in ("int", int)}
        for name, value in counts.items():
            _require(0 <= value <= 500, f"population.{name}", value, "must be in [0, 500]")
        _require(self.max_tries >= 1, "population.max_tries", self.max_tries, "must be >= 1")
        for name in ("walking_fraction", "ridden_fraction"):
            _require(0.0 <= getattr(self, name) <= 1.0, f"population.{name}", getattr(self, name), "must be in [0, 1]")
        _require(0 <= self.size_spread <= 0.3, "population.size_spread", self.size_spread, "must be in [0, 0.3]")
        _require(self.placement_radius_m >= 10, "population.placement_radius_m", self.placement_radius_m, "must be >= 10")
        _require(self.min_gap_m >= 0, "population.min_gap_m", self.min_gap_m, "must be >= 0")


@dataclass(frozen=True)
class SynthConfig:
    """Everything the generator needs besides the seed and the scene name.

    Attributes:
        timing, lidar, camera, road, population: the parts (see their classes).
        annotation_margin_m: each object's physical surface (what the LiDAR hits and the
            cameras draw) is its annotated box shrunk by this much on the sides and the top;
            the bottom stays on the ground. With range noise truncated below the margin,
            every LiDAR return of an object lies inside its annotated box, as with a
            careful annotator's tight-but-enclosing box.
    """

    timing: TimingConfig = field(default_factory=TimingConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    road: RoadConfig = field(default_factory=RoadConfig)
    population: PopulationConfig = field(default_factory=PopulationConfig)
    annotation_margin_m: float = 0.05

    def __post_init__(self) -> None:
        _require(0.0 <= self.annotation_margin_m <= 0.15, "annotation_margin_m", self.annotation_margin_m, "must be in [0, 0.15]")
        last_camera_ns = self.timing.camera_offset_ns(len(self.camera.rig) - 1)
        _require(last_camera_ns < self.timing.sweep_period_ns, "timing.camera_stagger_ms", self.timing.camera_stagger_ms,
                 f"all {len(self.camera.rig)} cameras must fire within one sweep period")
        noise_bound = 3 * self.lidar.range_noise_std_m
        _require(noise_bound <= max(self.annotation_margin_m, 1e-9) or self.lidar.range_noise_std_m == 0,
                 "lidar.range_noise_std_m", self.lidar.range_noise_std_m,
                 f"3 sigma ({noise_bound:.3f} m) must not exceed annotation_margin_m ({self.annotation_margin_m} m)")

    def with_overrides(
        self,
        *,
        num_keyframes: int | None = None,
        image_width: int | None = None,
        image_height: int | None = None,
    ) -> "SynthConfig":
        """A copy with the command-line knobs replaced (None keeps the current value)."""
        timing = self.timing if num_keyframes is None else dataclasses.replace(self.timing, num_keyframes=num_keyframes)
        camera = dataclasses.replace(
            self.camera,
            image_width=self.camera.image_width if image_width is None else image_width,
            image_height=self.camera.image_height if image_height is None else image_height,
        )
        return dataclasses.replace(self, timing=timing, camera=camera)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types: the fields (tuples as lists) plus the derived values under "derived"."""
        out = config_codec.to_plain(self)
        out["derived"] = {
            "sweep_period_ns": self.timing.sweep_period_ns,
            "num_sweeps": self.timing.num_sweeps,
            "keyframe_sweep_indices": list(self.timing.keyframe_sweep_indices),
            "duration_s": self.timing.duration_s,
            "beam_elevations_deg": [round(float(v), 6) for v in np.degrees(self.lidar.elevations_rad)],
            "focal_px": {m.name: self.camera.focal_px(m) for m in self.camera.rig},
            "kerb_offset_m": self.road.kerb_offset_m,
        }
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SynthConfig":
        """Inverse of `to_dict` ("derived" is ignored; missing fields keep their defaults).

        Raises:
            SynthConfigError: an unknown field name or a value out of range.
        """
        return config_codec.from_plain(cls, {k: v for k, v in data.items() if k != "derived"}, SynthConfigError)
