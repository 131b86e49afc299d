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

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.labeling.accumulate import lidar_to_global
from cm3d_pipeline.labeling.config import LiftConfig
from cm3d_pipeline.labeling.lanes import LaneIndex
from cm3d_pipeline.labeling.mask_points import mask_point_groups
from cm3d_pipeline.labeling.medoid import medoid_index
from cm3d_pipeline.labeling.priors import ShapePriors
from cm3d_pipeline.sensors.records import CameraInfo, Keyframe

ATTRIBUTES = {
    "car": "vehicle.stopped", "truck": "vehicle.stopped", "bus": "vehicle.stopped", "trailer": "vehicle.stopped",
    "construction_vehicle": "vehicle.stopped", "pedestrian": "pedestrian.standing",
    "motorcycle": "cycle.without_rider", "bicycle": "cycle.without_rider", "traffic_cone": "", "barrier": "",
}
SOURCE = "cm3d"


@dataclass(frozen=True)
class FrameGeometry:
    """What lifting needs about one keyframe besides its points and masks.

    Attributes:
        T_global_from_lidar: (4, 4) LiDAR pose at the keyframe time; its translation is the
            ego position of the compensation's bearing alpha.
        T_global_from_ego_at_camera: per camera with an image, ego pose at the image time.
    """

    scene: str
    frame: int
    timestamp_ns: int
    cameras: dict[str, CameraInfo]
    T_global_from_ego_at_camera: dict[str, NDArray]
    T_global_from_lidar: NDArray

    @classmethod
    def from_keyframe(cls, keyframe: Keyframe) -> "FrameGeometry":
        T = np.asarray(keyframe.sweep.T_global_from_ego) @ np.asarray(keyframe.T_ego_from_lidar)
        return cls(keyframe.scene, keyframe.index, keyframe.timestamp_ns, dict(keyframe.cameras),
                   dict(keyframe.T_global_from_ego_at_camera), T)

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


def cuboids_from_point_groups(
    points_global: NDArray,
    groups: list[NDArray],
    classes: list[str],
    scores: NDArray,
    geometry: FrameGeometry,
    lane_index: LaneIndex | None,
    priors: ShapePriors,
    config: LiftConfig,
) -> pa.Table:
    """One cuboid per non-empty point group (the group-to-box half of lifting).

    Args:
        points_global: (N, >=3) points, global frame, metres.
        groups: per object, int indices into points_global (each non-empty).
        classes, scores: per object, the class and the 2D score.
        lane_index: the scene's lane index, or None when the scene has no map.

    Returns:
        BOX_SCHEMA table, global frame, in group order.
    """
    if not groups:
        return empty_boxes()
    pts = np.asarray(points_global, dtype=np.float64)[:, :3]
    seeds = np.empty((len(groups), 3))
    bottoms = np.empty(len(groups))
    for i, g in enumerate(groups):
        p = pts[g]
        seeds[i] = p[medoid_index(p, chunk_rows=config.medoid_chunk_rows, max_points=config.medoid_max_points,
                                  seed=config.subsample_seed)]
        bottoms[i] = p[:, 2].min()
    lwh = priors.lwh(classes)
    yaw, sources = assign_headings(classes, seeds[:, :2], lane_index, config)
    xy = compensate_centres(seeds[:, :2], lwh, yaw, geometry.ego_xy) if config.compensate_medoid else seeds[:, :2]
    return boxes_table({
        "scene": geometry.scene, "frame": geometry.frame, "timestamp": geometry.timestamp_ns,
        "class": list(classes), "score": np.asarray(scores, dtype=np.float64),
        "x": xy[:, 0], "y": xy[:, 1], "z": bottoms + lwh[:, 2] / 2,
        "length": lwh[:, 0], "width": lwh[:, 1], "height": lwh[:, 2], "yaw": yaw,
        "source": SOURCE, "heading_source": sources, "num_points": np.array([len(g) for g in groups], dtype=np.int64),
        "attribute": [ATTRIBUTES.get(c, "") for c in classes],
    })


def lift_frame(
    masks: pa.Table,
    points_lidar: NDArray,
    geometry: FrameGeometry,
    lane_index: LaneIndex | None,
    priors: ShapePriors,
    config: LiftConfig,
) -> LiftResult:
    """Frame cuboids from the frame's masks (MASK_SCHEMA) and accumulated points.

    Args:
        masks: camera_masks rows of this frame (any cameras; image size per row).
        points_lidar: (N, >=3) accumulated points in the keyframe's LiDAR frame (lidar_sweeps).
        geometry: calibration and poses of the keyframe.
        lane_index: the scene's lane index, None or empty when the scene has no map.
        priors: size table.
        config: lifting parameters and switches.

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
    keep = [i for i, g in enumerate(groups) if g is not None]
    reasons.update(w for w in why if w)
    if not keep:
        reasons["no_points_in_any_mask"] = 1
        return LiftResult(empty_boxes(), reasons)
    classes = [str(c) for c in masks.column("class").to_pylist()]
    scores = np.asarray(masks.column("score").to_numpy(zero_copy_only=False), dtype=np.float64)
    boxes = cuboids_from_point_groups(points_global, [groups[i] for i in keep], [classes[i] for i in keep],
                                      scores[keep], geometry, lane_index, priors, config)
    return LiftResult(boxes, reasons, Counter(boxes.column("heading_source").to_pylist()), np.asarray(keep, np.int64))
