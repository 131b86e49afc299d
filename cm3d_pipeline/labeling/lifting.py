"""Lift 2D instance masks to 3D cuboids with LiDAR points, shape priors and lane headings.

METHOD.md section 2 (Projection, Cuboid). Per frame: project the accumulated points into every
camera once (depth > 2.3 m, inside the image), collect each (eroded) mask's points, take their
medoid as the centre seed, the class prior as the size, the nearest lane's yaw as the heading
(vehicle classes and barriers) or a fixed heading, push the centre away from the ego by the
compensation distance, and put z at the box centre (lowest masked point + h / 2). Output
boxes follow BOX_SCHEMA in the global frame; `heading_source` and `num_points` say how each
box was made. Masks to point groups: labeling/mask_points.py.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.geometry import wrap_angle, yaw_of_transform
from cm3d_pipeline.labeling.accumulate import lidar_to_global
from cm3d_pipeline.labeling.config import GroundConfig, LiftConfig, MotionConfig
from cm3d_pipeline.labeling.ground import GroundGrid, estimate_ground
from cm3d_pipeline.labeling.lanes import LaneIndex
from cm3d_pipeline.labeling.mask_points import keep_box_depth, mask_point_groups
from cm3d_pipeline.labeling.medoid import medoid_index
from cm3d_pipeline.labeling.motion import ObjectMotion, compensate, estimate_motion
from cm3d_pipeline.labeling.priors import ShapePriors
from cm3d_pipeline.labeling.shape_fit import anchored_centre, choose_heading, facing, lshape_axes, visible_long_axis
from cm3d_pipeline.sensors.records import CameraInfo, Keyframe

if TYPE_CHECKING:
    from cm3d_pipeline.sensors.reader import SceneLog

ATTRIBUTES = {
    "car": "vehicle.stopped", "truck": "vehicle.stopped", "bus": "vehicle.stopped", "trailer": "vehicle.stopped",
    "construction_vehicle": "vehicle.stopped", "pedestrian": "pedestrian.standing",
    "motorcycle": "cycle.without_rider", "bicycle": "cycle.without_rider", "traffic_cone": "", "barrier": "",
}
MOVING_ATTRIBUTES = {
    "car": "vehicle.moving", "truck": "vehicle.moving", "bus": "vehicle.moving", "trailer": "vehicle.moving",
    "construction_vehicle": "vehicle.moving", "pedestrian": "pedestrian.moving",
    "motorcycle": "cycle.with_rider", "bicycle": "cycle.with_rider",
}
SOURCE = "cm3d"


@dataclass(frozen=True)
class FrameGeometry:
    """What lifting needs about one keyframe besides its points and masks.

    Attributes:
        T_global_from_lidar: (4, 4) LiDAR pose at the keyframe time; its translation is the
            ego position of the compensation's bearing alpha.
        T_global_from_ego_at_camera: per camera with an image, ego pose at the image time.
        ego_yaw_rad: the ego's heading at the keyframe (the shape fit's default facing).
    """

    scene: str
    frame: int
    timestamp_ns: int
    cameras: dict[str, CameraInfo]
    T_global_from_ego_at_camera: dict[str, NDArray]
    T_global_from_lidar: NDArray
    ego_yaw_rad: float = 0.0

    @classmethod
    def from_keyframe(cls, keyframe: Keyframe) -> "FrameGeometry":
        T_ego = np.asarray(keyframe.sweep.T_global_from_ego)
        T = T_ego @ np.asarray(keyframe.T_ego_from_lidar)
        return cls(keyframe.scene, keyframe.index, keyframe.timestamp_ns, dict(keyframe.cameras),
                   dict(keyframe.T_global_from_ego_at_camera), T, yaw_of_transform(T_ego))

    @classmethod
    def from_log(cls, log: "SceneLog", index: int) -> "FrameGeometry":
        """The same as from_keyframe(log.keyframe(index)), reading only the keyframe's poses."""
        T_ego, at_camera = log.keyframe_poses(index)
        T = np.asarray(T_ego) @ np.asarray(log.T_ego_from_lidar)
        return cls(log.scene, index, log.info.keyframes[index].lidar_timestamp_ns, dict(log.cameras), at_camera, T,
                   yaw_of_transform(T_ego))

    @property
    def ego_xy(self) -> NDArray:
        """(2,) global xy of the LiDAR at the keyframe."""
        return np.asarray(self.T_global_from_lidar)[:2, 3]


@dataclass
class LiftResult:
    """Boxes of one frame plus why masks gave no box.

    Attributes:
        boxes: BOX_SCHEMA, global frame, one row per lifted mask.
        reasons: per reason ("no_points", "too_few_points", "camera_missing"), how many masks
            produced no box; frame-level reasons ("no_masks", "no_lidar_points",
            "no_points_in_any_mask") appear with count 1.
        heading_sources: per source ("lane", "fixed_class", "fixed_no_lane", "fixed_far_from_lane",
            "fixed_disabled"), how many boxes used it.
        mask_rows: (B,) int64, the input mask row each box was lifted from.
    """

    boxes: pa.Table
    reasons: Counter = field(default_factory=Counter)
    heading_sources: Counter = field(default_factory=Counter)
    mask_rows: NDArray = field(default_factory=lambda: np.zeros(0, np.int64))

    def metadata(self) -> dict[str, object]:
        return {"boxes": self.boxes.num_rows, "reasons": dict(self.reasons), "heading_sources": dict(self.heading_sources)}


def compensation_distance(lwh: NDArray, yaw_rad: NDArray, bearing_rad: NDArray) -> NDArray:
    """(B,) d = min(l / (2|cos(theta - alpha)|), w / (2|sin(theta - alpha)|)), metres.

    The distance from a box centre to its boundary along the ego-to-object ray: a car seen from
    behind (theta = alpha) moves l / 2, seen from the side w / 2. (The reference code swaps l
    and w.)
    """
    lwh = np.asarray(lwh, dtype=np.float64).reshape(-1, 3)
    rel = np.asarray(yaw_rad, dtype=np.float64) - np.asarray(bearing_rad, dtype=np.float64)
    c, s = np.abs(np.cos(rel)), np.abs(np.sin(rel))
    with np.errstate(divide="ignore"):
        along = np.where(c > 1e-12, lwh[:, 0] / (2 * c), np.inf)
        across = np.where(s > 1e-12, lwh[:, 1] / (2 * s), np.inf)
    return np.minimum(along, across)


def compensate_centres(centre_xy: NDArray, lwh: NDArray, yaw_rad: NDArray, ego_xy: NDArray) -> NDArray:
    """(B, 2) centres pushed away from ego_xy along the ego-to-object ray by compensation_distance."""
    centre_xy = np.asarray(centre_xy, dtype=np.float64).reshape(-1, 2)
    ray = centre_xy - np.asarray(ego_xy, dtype=np.float64).reshape(1, 2)
    alpha = np.arctan2(ray[:, 1], ray[:, 0])
    d = compensation_distance(lwh, yaw_rad, alpha)
    return centre_xy + d[:, None] * np.stack([np.cos(alpha), np.sin(alpha)], axis=1)


def assign_headings(
    classes: list[str], centre_xy: NDArray, lane_index: LaneIndex | None, config: LiftConfig
) -> tuple[NDArray, list[str]]:
    """(B,) yaw and the heading source of each box (see LiftResult.heading_sources)."""
    n = len(classes)
    yaw = np.full(n, config.fixed_heading_rad)
    sources = ["fixed_class"] * n
    wants = np.array([c in config.lane_heading_classes for c in classes], dtype=bool)
    if not wants.any():
        return yaw, sources
    if not config.lane_heading:
        return yaw, ["fixed_disabled" if w else s for w, s in zip(wants, sources)]
    if lane_index is None or len(lane_index) == 0:
        return yaw, ["fixed_no_lane" if w else s for w, s in zip(wants, sources)]
    q = lane_index.query(np.asarray(centre_xy)[wants])
    near = q.distance_m <= config.lane_max_distance_m
    idx = np.flatnonzero(wants)
    yaw[idx[near]] = q.yaw_rad[near]
    for i, ok in zip(idx, near):
        sources[i] = "lane" if ok else "fixed_far_from_lane"
    return yaw, sources


@dataclass
class ObjectPoints:
    """What lifting measured on one object's points (global frame, ground removed when known).

    Attributes:
        seed: (3,) medoid of the (motion-compensated) points.
        bottom: the lowest of those points (the box bottom without a ground grid; with one,
            cuboids_from_point_groups puts the box on the ground under the seed instead).
        fit_xy: (M, 2) the points the shape fit uses (near the seed).
        motion: the object's estimated motion.
    """

    seed: NDArray
    bottom: float
    fit_xy: NDArray
    motion: ObjectMotion


def measure_object(cls: str, points: NDArray, lag: NDArray | None, past: "PastPoints | None", lwh: NDArray,
                   ground: GroundGrid | None, motion_config: MotionConfig | None, config: LiftConfig, *,
                   off_ground: NDArray | None = None) -> ObjectPoints:
    """Seed, bottom, fit points and motion of one object from its masked points (N, 3), global.

    Ground points (below ground + margin) are dropped first unless that leaves none. With
    motion on, the keyframe points near their median (mask leakage onto the background left
    out) are matched to the past sweeps, and the past points are moved to the keyframe time
    before the medoid. off_ground: (N,) ground.off_ground(points) when the caller has it (one
    pass over the frame's points instead of one per object).
    """
    p = points
    if ground is not None:
        keep = ground.off_ground(p) if off_ground is None else off_ground
        if keep.any():
            p, lag = p[keep], (lag[keep] if lag is not None else None)
    radius = float(np.hypot(lwh[0], lwh[1])) / 2 + config.fit_radius_m
    motion = ObjectMotion.static()
    max_speed = motion_config.max_speed_mps.get(cls, 0.0) if motion_config is not None else 0.0
    if max_speed > 0 and lag is not None and past is not None:
        now = p[np.abs(lag) < 1e-4]
        if len(now):  # the object's keyframe points: those near their per-axis median (cheaper than a medoid)
            now = _near(now, np.median(now, axis=0), radius)
        if len(now) >= motion_config.min_points:
            motion = estimate_motion(now[:, :2], *past.near(now[:, :2].mean(axis=0), radius + max_speed * past.max_lag_s),
                                     motion_config, max_speed)
            if motion.moving and cls in motion_config.along_heading_classes and _sideways(now[:, :2], motion, lwh, motion_config):
                motion = ObjectMotion(np.zeros(2), False, motion.gain)
        if motion.moving:
            p = p.copy()
            p[:, :2] = compensate(p[:, :2], lag, motion.velocity)
    seed = _medoid(p, config)
    return ObjectPoints(seed, float(p[:, 2].min()), _near(p, seed, radius)[:, :2], motion)


def _sideways(now_xy: NDArray, motion: ObjectMotion, lwh: NDArray, config: MotionConfig) -> bool:
    """Whether a vehicle's motion runs more than config.max_sideways_deg off the long side its keyframe points show.

    Vehicles drive along their length; a sideways match is one with a neighbour (on the real AV2
    snippet a parked car of 189 points matched a passing car's trail at 17 m/s across its length).
    Points that do not show which side is long (a rear face) let the motion stand.
    """
    axis = visible_long_axis(lshape_axes(now_xy), lwh[0], lwh[1])
    if axis is None:
        return False
    off = abs(wrap_angle(2 * (np.arctan2(motion.velocity[1], motion.velocity[0]) - axis))) / 2
    return bool(off > np.deg2rad(config.max_sideways_deg))


def _medoid(p: NDArray, config: LiftConfig) -> NDArray:
    return p[medoid_index(p, chunk_rows=config.medoid_chunk_rows, max_points=config.medoid_max_points, seed=config.subsample_seed)]


def _near(p: NDArray, centre: NDArray, radius: float) -> NDArray:
    """The rows of p within `radius` of centre in BEV."""
    return p[np.hypot(p[:, 0] - centre[0], p[:, 1] - centre[1]) <= radius]


class PastPoints:
    """The non-ground points of the other sweeps (time lag != 0), sorted by x for radius queries.

    The order among equal x does not matter: `near` feeds a raster of counts.
    """

    def __init__(self, points_global: NDArray, lag: NDArray, ground: GroundGrid | None, *,
                 off_ground: NDArray | None = None) -> None:
        """off_ground: (N,) ground.off_ground(points_global) when the caller has it."""
        past = np.abs(lag) >= 1e-4
        if ground is not None:
            past &= ground.off_ground(points_global) if off_ground is None else off_ground
        order = np.argsort(points_global[past, 0])
        self.xy = points_global[past, :2][order]
        self.lag = lag[past][order]
        self.max_lag_s = float(np.abs(self.lag).max()) if len(self.lag) else 0.0

    def near(self, centre_xy: NDArray, radius: float) -> tuple[NDArray, NDArray]:
        """(P, 2) xy and (P,) lags of the points within `radius` (a square window) of centre_xy."""
        lo, hi = np.searchsorted(self.xy[:, 0], [centre_xy[0] - radius, centre_xy[0] + radius])
        xy, lag = self.xy[lo:hi], self.lag[lo:hi]
        ok = np.abs(xy[:, 1] - centre_xy[1]) <= radius
        return xy[ok], lag[ok]


def fit_headings(objects: list[ObjectPoints], classes: list[str], lwh: NDArray, yaw: NDArray, sources: list[str],
                 geometry: FrameGeometry, nearest_lane_yaw: NDArray, config: LiftConfig) -> tuple[NDArray, list[str]]:
    """Headings fitted to the objects' points where no lane gives one or the lane disagrees.

    The reference direction is the object's motion, else the nearest lane's travel direction
    at any distance (parked cars face along the road), else the ego's heading.
    Boxes of other classes, or with fewer than 3 fit points, keep their heading; a moving object
    of any class faces its motion.
    """
    yaw, sources = yaw.copy(), list(sources)
    agree = np.deg2rad(config.lane_agreement_deg)
    for i, obj in enumerate(objects):
        moving = obj.motion.moving
        motion_yaw = float(np.arctan2(obj.motion.velocity[1], obj.motion.velocity[0]))
        if classes[i] not in config.heading_fit_classes or len(obj.fit_xy) < 3:
            if moving:
                yaw[i], sources[i] = motion_yaw, "motion"
            continue
        fit = lshape_axes(obj.fit_xy)
        lane = sources[i] == "lane"
        road = nearest_lane_yaw[i] if np.isfinite(nearest_lane_yaw[i]) else geometry.ego_yaw_rad
        reference = motion_yaw if moving else road
        fitted = choose_heading(fit, lwh[i, 0], lwh[i, 1], reference)
        if lane and abs(wrap_angle(2 * (fitted - yaw[i]))) / 2 <= agree:
            if moving:
                yaw[i] = float(facing(yaw[i], motion_yaw))
            continue
        yaw[i], sources[i] = fitted, "lshape_motion" if moving else "lshape"
    return yaw, sources


def cuboids_from_point_groups(
    points_global: NDArray,
    groups: list[NDArray],
    classes: list[str],
    scores: NDArray,
    geometry: FrameGeometry,
    lane_index: LaneIndex | None,
    priors: ShapePriors,
    config: LiftConfig,
    *,
    time_lag: NDArray | None = None,
    ground: GroundGrid | None = None,
    motion: MotionConfig | None = None,
) -> pa.Table:
    """One cuboid per non-empty point group (the group-to-box half of lifting).

    Args:
        points_global: (N, >=3) points, global frame, metres.
        groups: per object, int indices into points_global (each non-empty).
        classes, scores: per object, the class and the 2D score.
        lane_index: the scene's lane index, or None when the scene has no map.
        time_lag: (N,) time lag of each point (lidar_sweeps column 4); needed by motion.
        ground: the frame's ground grid (global frame; points within its margin are ground), None
            for the paper's lowest-point bottoms.
        motion: motion estimation settings, None to leave every object static.

    Returns:
        BOX_SCHEMA table, global frame, in group order; vx, vy from the motion estimate.
    """
    if not groups:
        return empty_boxes()
    pts = np.asarray(points_global, dtype=np.float64)[:, :3]
    lag = None if time_lag is None else np.asarray(time_lag, dtype=np.float64)
    lwh = priors.lwh(classes)
    off = ground.off_ground(pts) if ground is not None else None  # once per frame, not per object
    past = PastPoints(pts, lag, ground, off_ground=off) if motion is not None and lag is not None else None
    objects = [measure_object(classes[i], pts[g], None if lag is None else lag[g], past, lwh[i], ground, motion, config,
                              off_ground=None if off is None else off[g])
               for i, g in enumerate(groups)]
    seeds = np.array([o.seed for o in objects])
    # the ground under each seed, one lookup for the frame; without a grid the lowest point
    bottoms = ground.height_at(seeds[:, :2]) if ground is not None else np.array([o.bottom for o in objects])
    velocity = np.array([o.motion.velocity for o in objects])
    yaw, sources = assign_headings(classes, seeds[:, :2], lane_index, config)
    if config.heading_fit:
        nearest = lane_index.query(seeds[:, :2]).yaw_rad if lane_index is not None else np.full(len(objects), np.nan)
        yaw, sources = fit_headings(objects, classes, lwh, yaw, sources, geometry, nearest, config)
    elif motion is not None:
        yaw, sources = _motion_headings(objects, yaw, sources)
    if config.centre_fit:
        xy = np.array([anchored_centre(o.fit_xy, yaw[i], lwh[i, 0], lwh[i, 1], geometry.ego_xy) if len(o.fit_xy) else o.seed[:2]
                       for i, o in enumerate(objects)])
    elif config.compensate_medoid:
        xy = compensate_centres(seeds[:, :2], lwh, yaw, geometry.ego_xy)
    else:
        xy = seeds[:, :2]
    return boxes_table({
        "scene": geometry.scene, "frame": geometry.frame, "timestamp": geometry.timestamp_ns,
        "class": list(classes), "score": np.asarray(scores, dtype=np.float64),
        "x": xy[:, 0], "y": xy[:, 1], "z": bottoms + lwh[:, 2] / 2,
        "length": lwh[:, 0], "width": lwh[:, 1], "height": lwh[:, 2], "yaw": yaw,
        "vx": velocity[:, 0], "vy": velocity[:, 1],
        "source": SOURCE, "heading_source": sources, "num_points": np.array([len(g) for g in groups], dtype=np.int64),
        "attribute": [box_attribute(c, o.motion.moving) for c, o in zip(classes, objects)],
    })


def _motion_headings(objects: list[ObjectPoints], yaw: NDArray, sources: list[str]) -> tuple[NDArray, list[str]]:
    """Without the shape fit: a moving object faces its motion (a lane heading is only flipped to it)."""
    yaw, sources = yaw.copy(), list(sources)
    for i, o in enumerate(objects):
        if o.motion.moving:
            motion_yaw = float(np.arctan2(o.motion.velocity[1], o.motion.velocity[0]))
            if sources[i] == "lane":
                yaw[i] = float(facing(yaw[i], motion_yaw))
            else:
                yaw[i], sources[i] = motion_yaw, "motion"
    return yaw, sources


def box_attribute(cls: str, moving: bool) -> str:
    """The nuScenes attribute of a lifted box: moving vehicles and cyclists say so."""
    if moving and cls in MOVING_ATTRIBUTES:
        return MOVING_ATTRIBUTES[cls]
    return ATTRIBUTES.get(cls, "")


def lift_frame(
    masks: pa.Table,
    points_lidar: NDArray,
    geometry: FrameGeometry,
    lane_index: LaneIndex | None,
    priors: ShapePriors,
    config: LiftConfig,
    *,
    ground: GroundConfig | None = None,
    motion: MotionConfig | None = None,
) -> LiftResult:
    """Frame cuboids from the frame's masks (MASK_SCHEMA) and accumulated points.

    Args:
        masks: camera_masks rows of this frame (any cameras; image size per row).
        points_lidar: (N, >=3) accumulated points in the keyframe's LiDAR frame (lidar_sweeps).
        geometry: calibration and poses of the keyframe.
        lane_index: the scene's lane index, None or empty when the scene has no map.
        priors: size table.
        config: lifting parameters and switches.
        ground: the local ground estimate's settings (used when enabled); None: the paper's
            lowest-point bottoms.
        motion: per-object motion settings (used when enabled and the points carry time lags);
            None: every object static.

    Returns:
        LiftResult; its boxes may be empty, with the reasons saying why.
    """
    reasons: Counter = Counter()
    if masks.num_rows == 0:
        reasons["no_masks"] = 1
        return LiftResult(empty_boxes(), reasons)
    if len(points_lidar) == 0:
        reasons["no_lidar_points"] = 1
        reasons["no_points"] += masks.num_rows
        return LiftResult(empty_boxes(), reasons)
    points_global = lidar_to_global(points_lidar, geometry.T_global_from_lidar)
    groups, why = mask_point_groups(masks, points_global, geometry.cameras, geometry.T_global_from_ego_at_camera, config)
    if config.box_depth:
        heights = np.array([config.box_depth_max_height_m.get(c, np.nan) for c in masks.column("class").to_pylist()],
                           dtype=np.float64)
        groups, deep = keep_box_depth(groups, masks, points_global, geometry.cameras, geometry.T_global_from_ego_at_camera,
                                      heights, config.box_depth_tolerance)
        why = [w or d for w, d in zip(why, deep)]
    keep = [i for i, g in enumerate(groups) if g is not None]
    reasons.update(w for w in why if w)
    if not keep:
        reasons["no_points_in_any_mask"] = 1
        return LiftResult(empty_boxes(), reasons)
    classes = [str(c) for c in masks.column("class").to_pylist()]
    scores = np.asarray(masks.column("score").to_numpy(zero_copy_only=False), dtype=np.float64)
    grid = estimate_ground(points_global, ground) if ground is not None and ground.enabled else None
    lags = np.asarray(points_lidar[:, 4], dtype=np.float64) if np.shape(points_lidar)[1] > 4 else None
    use_motion = motion if motion is not None and motion.enabled and lags is not None else None
    boxes = cuboids_from_point_groups(points_global, [groups[i] for i in keep], [classes[i] for i in keep],
                                      scores[keep], geometry, lane_index, priors, config, time_lag=lags, ground=grid,
                                      motion=use_motion)
    return LiftResult(boxes, reasons, Counter(boxes.column("heading_source").to_pylist()), np.asarray(keep, np.int64))
