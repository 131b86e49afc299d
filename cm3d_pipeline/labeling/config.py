"""Parameters and ablation switches of the 3D labeling stages (METHOD.md section 2).

One frozen `LabelingConfig` holds every refinement switch of the paper's ablation (synonym
prompts, multi-sweep accumulation, mask erosion, medoid compensation, cross-camera NMS, late
fusion) and the numbers each stage uses, so an ablation row is a configuration, nothing else.
Configs round-trip through plain dicts (`to_dict` / `from_dict`) for run metadata and JSON.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from cm3d_pipeline import config_codec
from cm3d_pipeline.classes import CLASSES
from cm3d_pipeline.errors import ConfigValueError
from cm3d_pipeline.sensors.records import SweepDirection

PriorTable = Literal["llm", "dataset_mean"]
BevBackend = Literal["components", "sam"]
CalibrationMethod = Literal["temperature", "linear"]

BY_SHAPE = "by_shape"
LANE_HEADING_CLASSES = ("car", "truck", "bus", "trailer", "construction_vehicle", "barrier")

# CenterPoint's circle-NMS radii, squared metres on BEV centre distance (METHOD.md section 2).
NMS_THRESHOLDS_M2 = {
    "car": 4.0, "truck": 12.0, "construction_vehicle": 12.0, "bus": 10.0, "trailer": 10.0,
    "barrier": 1.0, "motorcycle": 0.85, "bicycle": 0.85, "pedestrian": 0.175, "traffic_cone": 0.175,
}


# The tallest plausible object per class (m), for the deepest a 2D box's height allows
# (lift.box_depth): road-user heights as they come (vans, lorries at the 4 m road limit,
# delineator posts), not one dataset's.
BOX_DEPTH_MAX_HEIGHT_M = {
    "car": 2.3, "truck": 4.5, "bus": 4.6, "trailer": 4.6, "construction_vehicle": 4.6, "pedestrian": 2.1,
    "motorcycle": 2.0, "bicycle": 2.0, "traffic_cone": 1.4, "barrier": 1.4,
}


# Fastest plausible speed per class (m/s) for the motion search; cones and barriers never move.
MAX_SPEED_MPS = {
    "car": 20.0, "truck": 20.0, "bus": 20.0, "trailer": 20.0, "construction_vehicle": 10.0,
    "motorcycle": 20.0, "bicycle": 10.0, "pedestrian": 3.0,
}


# Largest distance (m) between a track's predicted centre and a keyframe's box for them to be
# the same object: CenterPoint's nuScenes tracking distances for keyframes 0.5 s apart (car 4,
# truck 4, bus 5.5, trailer 3, motorcycle 13, bicycle 3); pedestrians 1.5 instead of 1 and the
# static classes 2, since lifted centres scatter more than a trained detector's (0.3-0.5 m).
TRACK_MAX_DISTANCE_M = {
    "car": 4.0, "truck": 4.0, "bus": 5.5, "trailer": 3.0, "construction_vehicle": 3.0, "pedestrian": 1.5,
    "motorcycle": 13.0, "bicycle": 3.0, "traffic_cone": 2.0, "barrier": 2.0, "object": 2.0,
}


class LabelingConfigError(ConfigValueError):
    """A labeling parameter is out of range; the message names the field and the value."""

    config_name = "labeling config"


_require = LabelingConfigError.require


@dataclass(frozen=True)
class SweepConfig:
    """LiDAR accumulation.

    Attributes:
        accumulate: ablation switch; False uses the keyframe sweep alone.
        num_sweeps: sweeps including the keyframe's (3, not the usual 10: moving objects smear).
        direction: "past" (causal, the paper's wording) or "future" (the reference code's choice).
        ego_radius_m: points with |x| and |y| both below this, in each sweep's sensor frame, are
            the ego body and are dropped.
        max_lag_s: a sweep more than this before (or after) the keyframe is not accumulated,
            whatever num_sweeps says. Per-object motion moves a moving object's points across the
            tenths of a second between 10-20 Hz sweeps; across the 0.5 s between the keyframes of
            an extract without sweep files, a walker smears by a body width and a car by metres
            (scene-0523, oracle 2D: mAP 0.311 with the two past keyframes, 0.354 with the
            keyframe alone; pedestrians' AP 0.09 -> 0.44). Such a log's static objects still
            get every keyframe's points: the scene step pools them per track (`tracks.static_boxes`).
    """

    accumulate: bool = True
    num_sweeps: int = 3
    direction: SweepDirection = "past"
    ego_radius_m: float = 1.5
    max_lag_s: float = 0.3

    def __post_init__(self) -> None:
        _require(1 <= self.num_sweeps <= 50, "sweeps.num_sweeps", self.num_sweeps, "must be in [1, 50]")
        _require(self.direction in ("past", "future"), "sweeps.direction", self.direction, "must be 'past' or 'future'")
        _require(self.ego_radius_m >= 0, "sweeps.ego_radius_m", self.ego_radius_m, "must be >= 0")
        _require(self.max_lag_s >= 0, "sweeps.max_lag_s", self.max_lag_s, "must be >= 0")

    @property
    def effective_num_sweeps(self) -> int:
        """Sweeps actually read: 1 when accumulation is switched off."""
        return self.num_sweeps if self.accumulate else 1


@dataclass(frozen=True)
class GroundConfig:
    """The local ground estimate per keyframe (labeling/ground.py), used by lifting and the BEV boxes.

    Attributes:
        enabled: switch; False keeps the paper's ground handling (box bottom = lowest masked
            point; BEV ground = one modal height per frame).
        cell_m: grid cell size.
        range_m: the grid covers this far from the points' xy median in x and y.
        quantile: per cell, this quantile of the point heights is the ground.
        max_step_m: a cell this far above the low (20th percentile) cells of its neighbourhood is not ground (a
            car roof hiding the road); its height is taken from the nearest ground cell.
        window_cells: side of that neighbourhood, cells.
        margin_m: points lower than ground + margin are ground: they leave the masks before
            the medoid and the BEV image.
    """

    enabled: bool = True
    cell_m: float = 1.0
    range_m: float = 80.0
    quantile: float = 0.1
    max_step_m: float = 0.1
    window_cells: int = 7
    margin_m: float = 0.2

    def __post_init__(self) -> None:
        _require(self.cell_m > 0, "ground.cell_m", self.cell_m, "must be > 0")
        _require(self.range_m > 0 and self.range_m / self.cell_m <= 4096, "ground.range_m", self.range_m,
                 "must be > 0 and at most 4096 cells from the centre")
        _require(0 <= self.quantile <= 1, "ground.quantile", self.quantile, "must be in [0, 1]")
        _require(self.max_step_m > 0, "ground.max_step_m", self.max_step_m, "must be > 0 (inf keeps every cell)")
        _require(self.window_cells >= 1 and self.window_cells % 2 == 1, "ground.window_cells", self.window_cells, "must be odd and >= 1")
        _require(self.margin_m >= 0, "ground.margin_m", self.margin_m, "must be >= 0")


@dataclass(frozen=True)
class MotionConfig:
    """Per-object motion from the accumulated sweeps (labeling/motion.py): velocity and compensation.

    Attributes:
        enabled: switch; estimate each lifted object's BEV velocity by matching its keyframe
            points to the past sweeps' points around it, move its past-sweep points to the
            keyframe time, and write the velocity into the box (vx, vy). Needs accumulation
            (a keyframe sweep alone gives no motion: velocity 0).
        max_speed_mps: per class, the search covers speeds up to this; classes not listed
            (traffic cones, barriers) never move, so their points are never shifted.
        cell_m: BEV raster cell of the matching.
        min_speed_mps: slower estimates count as static (velocity 0, points left alone).
        min_gain: the best match must score this much above the zero-motion match (ratio)
            for the object to count as moving.
        min_points: objects with fewer keyframe points are left static.
        along_heading_classes: classes that move along their long side (vehicles, cycles): a
            match more than `max_sideways_deg` off the long side their keyframe points show is
            a match with a neighbour, and the object is left static.
        max_sideways_deg: that limit, degrees.
    """

    enabled: bool = True
    max_speed_mps: dict[str, float] = field(default_factory=lambda: dict(MAX_SPEED_MPS))
    cell_m: float = 0.2
    min_speed_mps: float = 0.5
    min_gain: float = 1.1
    min_points: int = 10
    along_heading_classes: tuple[str, ...] = ("car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle",
                                              "bicycle")
    max_sideways_deg: float = 30.0

    def __post_init__(self) -> None:
        bad = {k: v for k, v in self.max_speed_mps.items() if not v > 0}
        _require(not bad, "motion.max_speed_mps", bad, "speeds must be > 0 m/s")
        _require(self.cell_m > 0, "motion.cell_m", self.cell_m, "must be > 0")
        _require(self.min_speed_mps >= 0, "motion.min_speed_mps", self.min_speed_mps, "must be >= 0")
        _require(self.min_gain >= 1, "motion.min_gain", self.min_gain, "must be >= 1")
        _require(self.min_points >= 1, "motion.min_points", self.min_points, "must be >= 1")
        _require(0 <= self.max_sideways_deg <= 90, "motion.max_sideways_deg", self.max_sideways_deg, "must be in [0, 90]")


@dataclass(frozen=True)
class LiftConfig:
    """Mask-to-cuboid lifting (frame_cuboids).

    Attributes:
        min_depth_m: points must be farther than this in front of a camera.
        erode_masks: erode each mask with a square kernel before collecting its points (METHOD.md:
            3x3, once). The one erosion of the pipeline: camera_masks stores the segmenter's masks
            as they are, so the ablation's "+erosion" row needs no re-segmentation.
        erosion_kernel_px, erosion_iterations: the erosion (3x3, once).
        min_points: masks with fewer points produce no box (reason "too_few_points").
        medoid_max_points: above this many points the medoid is computed on a deterministic
            subsample of this size (exact on the subsample).
        medoid_chunk_rows: rows of the distance matrix held at once (memory ~ rows x N floats).
        subsample_seed: seed of the deterministic subsample.
        shape_priors: "llm" (default) or "dataset_mean": which data file gives [w, l, h].
        lane_heading: switch; False gives every box the fixed heading.
        lane_heading_classes: classes whose heading comes from the nearest lane.
        lane_step_m: lane discretisation step.
        lane_max_distance_m: a lane pose farther than this from the centre is not used (the box
            gets the fixed heading, source "fixed_far_from_lane"); math.inf uses any lane.
        fixed_heading_rad: heading of classes without a lane heading (and of fallbacks).
        compensate_medoid: ablation switch; push the centre away from the ego by
            d = min(l / (2|cos(theta - alpha)|), w / (2|sin(theta - alpha)|)).
        heading_fit: switch; fit the heading of `heading_fit_classes` to the masked points (an
            L-shape search over yaw in BEV, labeling/shape_fit.py) where no lane is near or the
            lane disagrees by more than `lane_agreement_deg`; direction from the object's motion,
            else the lane, else the ego's heading. Source "lshape" / "lshape_motion".
        heading_fit_classes: classes whose heading may come from the fit (elongated ones).
        lane_agreement_deg: a fitted heading further than this from the lane's (mod 180) wins.
        centre_fit: switch; place the prior-size box against the visible faces of the masked
            points (the side facing the ego) instead of pushing the medoid along the ray.
        fit_radius_m: points farther than this plus the prior's half diagonal from the medoid
            are left out of the fit (mask leakage onto the background).
        box_depth: switch; keep of each mask's points those no deeper than its 2D box height
            allows for the class's tallest plausible height `box_depth_max_height_m` (pinhole:
            depth <= fy * height / box pixels), so the background a mask takes in does not pull
            the box away (labeling/mask_points.keep_box_depth).
        box_depth_max_height_m: per class, the tallest plausible object; classes not listed are
            not filtered.
        box_depth_tolerance: the depth limit is raised by this factor (the 2D box's own error).
    """

    min_depth_m: float = 2.3
    erode_masks: bool = True
    erosion_kernel_px: int = 3
    erosion_iterations: int = 1
    min_points: int = 1
    medoid_max_points: int = 512
    medoid_chunk_rows: int = 1024
    subsample_seed: int = 0
    shape_priors: PriorTable = "llm"
    lane_heading: bool = True
    lane_heading_classes: tuple[str, ...] = LANE_HEADING_CLASSES
    lane_step_m: float = 0.5
    lane_max_distance_m: float = 10.0
    fixed_heading_rad: float = 0.0
    compensate_medoid: bool = True
    heading_fit: bool = True
    heading_fit_classes: tuple[str, ...] = ("car", "truck", "bus", "trailer", "construction_vehicle", "barrier",
                                            "motorcycle", "bicycle")
    lane_agreement_deg: float = 30.0
    centre_fit: bool = True
    fit_radius_m: float = 0.5
    box_depth: bool = True
    box_depth_max_height_m: dict[str, float] = field(default_factory=lambda: dict(BOX_DEPTH_MAX_HEIGHT_M))
    box_depth_tolerance: float = 0.25

    def __post_init__(self) -> None:
        _require(0 <= self.lane_agreement_deg <= 90, "lift.lane_agreement_deg", self.lane_agreement_deg, "must be in [0, 90]")
        _require(self.fit_radius_m >= 0, "lift.fit_radius_m", self.fit_radius_m, "must be >= 0")
        _require(self.box_depth_tolerance >= 0, "lift.box_depth_tolerance", self.box_depth_tolerance, "must be >= 0")
        bad = {k: v for k, v in self.box_depth_max_height_m.items() if not v > 0}
        _require(not bad, "lift.box_depth_max_height_m", bad, "heights must be > 0 m")
        _require(self.min_depth_m >= 0, "lift.min_depth_m", self.min_depth_m, "must be >= 0")
        _require(self.erosion_kernel_px >= 1, "lift.erosion_kernel_px", self.erosion_kernel_px, "must be >= 1")
        _require(self.erosion_iterations >= 0, "lift.erosion_iterations", self.erosion_iterations, "must be >= 0")
        _require(self.min_points >= 1, "lift.min_points", self.min_points, "must be >= 1")
        _require(self.medoid_max_points >= 1, "lift.medoid_max_points", self.medoid_max_points, "must be >= 1")
        _require(self.medoid_chunk_rows >= 1, "lift.medoid_chunk_rows", self.medoid_chunk_rows, "must be >= 1")
        _require(self.shape_priors in ("llm", "dataset_mean"), "lift.shape_priors", self.shape_priors, "must be 'llm' or 'dataset_mean'")
        _require(self.lane_step_m > 0, "lift.lane_step_m", self.lane_step_m, "must be > 0")
        _require(self.lane_max_distance_m > 0, "lift.lane_max_distance_m", self.lane_max_distance_m, "must be > 0")
        _require(math.isfinite(self.fixed_heading_rad), "lift.fixed_heading_rad", self.fixed_heading_rad, "must be finite")


@dataclass(frozen=True)
class NmsConfig:
    """Cross-camera circle NMS (nms_cuboids).

    Attributes:
        enabled: ablation switch; False passes the frame cuboids through.
        thresholds_m2: per class, suppress a lower-scored box whose BEV centre lies closer than
            sqrt(threshold) metres; classes missing here are never suppressed.
    """

    enabled: bool = True
    thresholds_m2: dict[str, float] = field(default_factory=lambda: dict(NMS_THRESHOLDS_M2))

    def __post_init__(self) -> None:
        bad = {k: v for k, v in self.thresholds_m2.items() if not v >= 0}
        _require(not bad, "nms.thresholds_m2", bad, "thresholds must be >= 0 squared metres")


@dataclass(frozen=True)
class BevConfig:
    """SAM3D-style class-agnostic LiDAR-only boxes (bev_boxes); frame: keyframe LiDAR frame.

    Attributes:
        range_m: the image covers [-range_m, range_m] in x and y.
        cell_m: pixel size.
        ground_bin_m: histogram bin of the modal (ground) height.
        ground_margin_m: points below mode + margin are ground (painted black).
        dilation_px: max-pool (dilation) kernel applied once.
        backend: "components" (offline: connected components of the occupancy image) or "sam"
            (a point-grid-prompted segmenter passed in by the caller).
        grid_size: SAM prompt grid (grid_size x grid_size, kept on non-black pixels only).
        min_predicted_iou, min_stability, mask_nms_iou: SAM mask filters.
        min_area_m2, max_area_m2, min_aspect, max_aspect, min_height_m: rectangle filters.
    """

    range_m: float = 30.0
    cell_m: float = 0.1
    ground_bin_m: float = 0.01
    ground_margin_m: float = 0.2
    dilation_px: int = 3
    backend: BevBackend = "components"
    grid_size: int = 32
    min_predicted_iou: float = 0.88
    min_stability: float = 0.95
    mask_nms_iou: float = 0.7
    min_area_m2: float = 2.0
    max_area_m2: float = 50.0
    min_aspect: float = 1.5
    max_aspect: float = 4.0
    min_height_m: float = 0.8

    def __post_init__(self) -> None:
        _require(self.range_m > 0 and self.cell_m > 0, "bev.range_m/cell_m", (self.range_m, self.cell_m), "must be > 0")
        _require(self.image_size_px <= 8192, "bev.range_m/cell_m", (self.range_m, self.cell_m), "image would exceed 8192 px")
        _require(self.backend in ("components", "sam"), "bev.backend", self.backend, "must be 'components' or 'sam'")
        _require(self.dilation_px >= 1, "bev.dilation_px", self.dilation_px, "must be >= 1")
        _require(self.min_area_m2 <= self.max_area_m2, "bev.min_area_m2", self.min_area_m2, "must be <= max_area_m2")
        _require(1.0 <= self.min_aspect <= self.max_aspect, "bev.min_aspect", self.min_aspect, "need 1 <= min <= max_aspect")

    @property
    def image_size_px(self) -> int:
        """Side of the square BEV image in pixels (600 for 30 m at 0.1 m)."""
        return int(round(2 * self.range_m / self.cell_m))


@dataclass(frozen=True)
class FusionConfig:
    """Late fusion of CM3D boxes with LiDAR-only boxes (fused_pseudo_labels).

    Attributes:
        enabled: ablation switch; False returns the CM3D boxes unchanged.
        match_iou: Hungarian matching on rotated BEV IoU keeps pairs at or above this.
        keep_unmatched_lidar: switch; keep LiDAR-only boxes no CM3D box matched as extra labels
            (proposals for objects the 2D detector missed; the paper drops them).
        unmatched_lidar_class: class of the kept boxes: "by_shape" (the class whose shape prior
            is nearest the box's size, labeling/proposals.py; boxes near no prior are dropped)
            or one fixed class name.
        proposal_max_size_error: "by_shape" keeps a box only if the mean |log(size / prior)|
            over length, width and height is at most this (0.3: about 35 % off per side).
        proposal_score_scale: the kept boxes' calibrated scores are multiplied by this, so they
            rank below camera-backed boxes.
        use_calibration: calibrate the LiDAR-only scores with the `fusion_calibration` asset when
            it is materialized (a dependency of fused_pseudo_labels, so a refit marks it stale).
        label_lidar_only_frames: a keyframe without any camera image (a LiDAR-only log, or an
            image gap) gets its LiDAR-only boxes as labels, class-agnostic ("object"), with
            calibrated scores; False leaves such frames without labels.
    """

    enabled: bool = True
    match_iou: float = 0.2
    keep_unmatched_lidar: bool = True
    unmatched_lidar_class: str = "by_shape"
    proposal_max_size_error: float = 0.3
    proposal_score_scale: float = 0.1
    use_calibration: bool = True
    label_lidar_only_frames: bool = True

    def __post_init__(self) -> None:
        _require(0 < self.match_iou <= 1, "fusion.match_iou", self.match_iou, "must be in (0, 1]")
        _require(self.unmatched_lidar_class == BY_SHAPE or self.unmatched_lidar_class in CLASSES, "fusion.unmatched_lidar_class",
                 self.unmatched_lidar_class, f"must be {BY_SHAPE!r} or one of {list(CLASSES)}")
        _require(self.proposal_max_size_error > 0, "fusion.proposal_max_size_error", self.proposal_max_size_error, "must be > 0")
        _require(0 < self.proposal_score_scale <= 1, "fusion.proposal_score_scale", self.proposal_score_scale, "must be in (0, 1]")


@dataclass(frozen=True)
class TrackConfig:
    """Labels that use the whole scene (the last step of fused_pseudo_labels, labeling/tracks.py).

    Attributes:
        enabled: switch; associate each keyframe's labels with the scene's tracks (nearest-first
            matching per class on BEV centre distance after a constant-velocity
            prediction), fill `track_id`, give every box of a track the track's class, and give
            moving tracks their velocity (a linear fit over `velocity_window_s` around each box)
            and, for the classes that move along their heading, the heading of their motion.
        max_distance_m: per class, the matching distance around the predicted centre; a track
            seen once (no velocity yet) may also move up to its class's `motion.max_speed_mps`.
        max_gap_keyframes: a track unseen for more keyframes than this ends.
        velocity_window_s: half-width of the time window of each box's velocity fit.
        min_travel_m: a track is moving when its fitted speed is at least `motion.min_speed_mps`
            and its fitted travel over the track is at least this (one box's centre noise does not
            make a parked car move).
        static_boxes: switch; a track that does not move gets one box in the global frame fitted
            to all its observations (its points of every keyframe in the world frame, the L-shape
            fit on their union, the longer of the visible extent and the class prior per side),
            written back to every keyframe it is seen in.
        point_margin_m: the points of an observation are those within its box grown by this.
        traffic_facing: switch; a static vehicle with no map lane near faces the way the nearest
            observed traffic runs (the scene's moving tracks and the ego's path within
            `lift.lane_max_distance_m`, along its axis within `lift.lane_agreement_deg`): the map
            lane's rule with lanes the scene itself shows.
        persistence: switch; a track seen in one keyframe only (of a scene of several) whose
            score is below `min_single_score` is dropped, and a gap of up to `max_gap_keyframes` inside a track is
            filled by interpolation (source "track_interpolated", the lower neighbouring score).
        min_single_score: that score.
        track_score: switch; in a scene of several keyframes every box's score is multiplied by
            n / (n + 1), n the keyframes its track was observed in (before any gap is filled): an
            object found in many keyframes ranks above one found once, which AP rewards (a
            one-keyframe track's score halves; the 2D score stays the other factor).
    """

    enabled: bool = True
    max_distance_m: dict[str, float] = field(default_factory=lambda: dict(TRACK_MAX_DISTANCE_M))
    max_gap_keyframes: int = 1
    velocity_window_s: float = 1.5
    min_travel_m: float = 1.0
    static_boxes: bool = True
    point_margin_m: float = 0.3
    traffic_facing: bool = True
    persistence: bool = True
    min_single_score: float = 0.3
    track_score: bool = True

    def __post_init__(self) -> None:
        bad = {k: v for k, v in self.max_distance_m.items() if not v > 0}
        _require(not bad, "tracks.max_distance_m", bad, "distances must be > 0 m")
        _require(self.max_gap_keyframes >= 0, "tracks.max_gap_keyframes", self.max_gap_keyframes, "must be >= 0")
        _require(self.velocity_window_s > 0, "tracks.velocity_window_s", self.velocity_window_s, "must be > 0")
        _require(self.min_travel_m >= 0, "tracks.min_travel_m", self.min_travel_m, "must be >= 0")
        _require(self.point_margin_m >= 0, "tracks.point_margin_m", self.point_margin_m, "must be >= 0")
        _require(0 <= self.min_single_score <= 1, "tracks.min_single_score", self.min_single_score, "must be in [0, 1]")


@dataclass(frozen=True)
class LabelingConfig:
    """Every parameter and ablation switch of the 3D stages.

    Attributes:
        synonym_prompts: ablation switch read by the 2D stage (prompt synonyms); recorded here
            so one config regenerates a whole ablation row.
        sweeps, ground, motion, lift, nms, bev, fusion: the stage configs.
        tracks: the scene-level step (tracks, one box per static object, persistence).
    """

    synonym_prompts: bool = True
    sweeps: SweepConfig = field(default_factory=SweepConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    lift: LiftConfig = field(default_factory=LiftConfig)
    nms: NmsConfig = field(default_factory=NmsConfig)
    bev: BevConfig = field(default_factory=BevConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    tracks: TrackConfig = field(default_factory=TrackConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict (tuples become lists, inf becomes the string "inf")."""
        return config_codec.to_plain(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "LabelingConfig":
        """Inverse of to_dict; unknown keys raise LabelingConfigError."""
        return config_codec.from_plain(cls, data, LabelingConfigError)

    def with_overrides(self, **dotted: Any) -> "LabelingConfig":
        """A copy with fields replaced, e.g. with_overrides(**{"nms.enabled": False})."""
        return config_codec.with_overrides(self, LabelingConfigError, **dotted)


# The switches beyond the paper, in the order the ablation adds them after the paper's rows.
BEYOND_PAPER_STEPS = (("+ground", "ground.enabled"), ("+motion", "motion.enabled"), ("+heading_fit", "lift.heading_fit"),
                      ("+centre_fit", "lift.centre_fit"), ("+box_depth", "lift.box_depth"),
                      ("+lidar_proposals", "fusion.keep_unmatched_lidar"), ("+tracks", "tracks.enabled"), ("+static_boxes", "tracks.static_boxes"),
                      ("+traffic_facing", "tracks.traffic_facing"), ("+persistence", "tracks.persistence"),
                      ("+track_score", "tracks.track_score"))


def ablation_configs() -> dict[str, LabelingConfig]:
    """The cumulative ablation rows as configs: the paper's (baseline, + prompts, ..., + late
    fusion, every switch beyond the paper off), then one row per switch beyond the paper; the
    last row is the defaults."""
    off = LabelingConfig().with_overrides(**{
        "synonym_prompts": False, "sweeps.accumulate": False, "lift.erode_masks": False,
        "lift.compensate_medoid": False, "nms.enabled": False, "fusion.enabled": False,
        **{switch: False for _, switch in BEYOND_PAPER_STEPS},
    })
    steps = [("+prompts", "synonym_prompts"), ("+accumulation", "sweeps.accumulate"), ("+erosion", "lift.erode_masks"),
             ("+compensation", "lift.compensate_medoid"), ("+nms", "nms.enabled"), ("+late_fusion", "fusion.enabled"),
             *BEYOND_PAPER_STEPS]
    rows = {"baseline": off}
    current = off
    for name, switch in steps:
        current = current.with_overrides(**{switch: True})
        rows[name] = current
    return rows
