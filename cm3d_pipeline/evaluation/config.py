"""Evaluation settings as data: class ranges, thresholds, attribute and TP-metric tables.

`NUSCENES_DETECTION` is the devkit's `detection_cvpr_2019` configuration. The special cases the
devkit writes inline in `evaluate.py` (no orientation, velocity or attribute error for traffic
cones; no velocity or attribute error for barriers; barrier yaw defined only up to 180 degrees)
live here once, as tables, and every module reads them from the config it is given.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from cm3d_pipeline.classes import AGNOSTIC_CLASS, CLASSES
from cm3d_pipeline.evaluation.errors import EvaluationConfigError

ATTRIBUTE_NAMES: tuple[str, ...] = (
    "pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing",
    "cycle.with_rider", "cycle.without_rider", "vehicle.moving", "vehicle.parked", "vehicle.stopped",
)

TP_METRICS: tuple[str, ...] = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")

TP_METRIC_LABELS: dict[str, str] = {
    "trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE",
}
TP_ERROR_NAMES: tuple[str, ...] = tuple(TP_METRIC_LABELS[m] for m in TP_METRICS)  # mATE, mASE, mAOE, mAVE, mAAE

NUSCENES_CLASS_RANGE_M: dict[str, float] = {
    "car": 50.0, "truck": 50.0, "bus": 50.0, "trailer": 50.0, "construction_vehicle": 50.0,
    "pedestrian": 40.0, "motorcycle": 40.0, "bicycle": 40.0, "traffic_cone": 30.0, "barrier": 30.0,
}

# TP metrics that nuScenes leaves undefined (reported as NaN, skipped by the nan-mean) per class.
UNDEFINED_TP_METRICS: dict[str, tuple[str, ...]] = {
    "traffic_cone": ("attr_err", "vel_err", "orient_err"),
    "barrier": ("attr_err", "vel_err"),
}

# Period of the yaw used for the orientation error; barriers look the same turned by 180 degrees.
ORIENTATION_PERIOD_RAD: dict[str, float] = {"barrier": math.pi}

BIKE_RACK_CLASSES: tuple[str, ...] = ("bicycle", "motorcycle")


# Waymo-style IoU thresholds: vehicles 0.7, pedestrians and cyclists 0.5. Cones and barriers are
# not in Waymo's taxonomy and are not evaluated by default (see docs/evaluation.md).
WAYMO_IOU_THRESHOLDS: dict[str, float] = {
    "car": 0.7, "truck": 0.7, "bus": 0.7, "trailer": 0.7, "construction_vehicle": 0.7,
    "pedestrian": 0.5, "motorcycle": 0.5, "bicycle": 0.5,
}


@dataclass(frozen=True)
class DetectionConfig:
    """Settings of a centre-distance detection evaluation (nuScenes protocol and variants).

    Attributes:
        class_range: Class name -> evaluation range in metres (strict `<` on the xy distance
            from the ego). Its keys, in order, are the evaluated classes.
        dist_ths: Centre-distance match thresholds, metres (a match needs distance < threshold).
        dist_th_tp: The threshold whose matches give the TP errors; must be in `dist_ths`.
        min_recall: Recall bins at or below this are ignored by AP and TP errors.
        min_precision: Precision subtracted (and clipped at 0) before averaging AP.
        max_boxes_per_sample: Most predictions a sample may have, counted before filtering.
        mean_ap_weight: Weight of mAP in NDS (the five TP scores have weight 1 each).
        undefined_tp_metrics: Class -> TP metrics reported as NaN for that class.
        orientation_period_rad: Class -> yaw period for the orientation error (default 2 pi).
    """

    class_range: Mapping[str, float] = field(default_factory=lambda: dict(NUSCENES_CLASS_RANGE_M))
    dist_ths: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    dist_th_tp: float = 2.0
    min_recall: float = 0.1
    min_precision: float = 0.1
    max_boxes_per_sample: int = 500
    mean_ap_weight: int = 5
    undefined_tp_metrics: Mapping[str, tuple[str, ...]] = field(
        default_factory=lambda: dict(UNDEFINED_TP_METRICS)
    )
    orientation_period_rad: Mapping[str, float] = field(
        default_factory=lambda: dict(ORIENTATION_PERIOD_RAD)
    )

    def __post_init__(self) -> None:
        if not self.class_range:
            raise EvaluationConfigError("class_range must name at least one class")
        if self.dist_th_tp not in self.dist_ths:
            raise EvaluationConfigError(
                f"dist_th_tp {self.dist_th_tp} must be one of dist_ths {list(self.dist_ths)}"
            )
        if any(t <= 0 for t in self.dist_ths):
            raise EvaluationConfigError(f"distance thresholds must be > 0, got {list(self.dist_ths)}")
        if not 0 <= self.min_precision < 1:
            raise EvaluationConfigError(f"min_precision must be in [0, 1), got {self.min_precision}")
        if not 0 <= self.min_recall <= 1:
            raise EvaluationConfigError(f"min_recall must be in [0, 1], got {self.min_recall}")
        for name, metrics in self.undefined_tp_metrics.items():
            unknown = set(metrics) - set(TP_METRICS)
            if unknown:
                raise EvaluationConfigError(f"undefined_tp_metrics[{name!r}]: unknown {sorted(unknown)}")

    @property
    def class_names(self) -> tuple[str, ...]:
        """The evaluated classes, in the order of `class_range`."""
        return tuple(self.class_range)

    @property
    def max_dist_th(self) -> float:
        """The largest match threshold, metres."""
        return max(self.dist_ths)

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly form, with the devkit's key names where they exist."""
        return {
            "class_range": dict(self.class_range),
            "dist_fcn": "center_distance",
            "dist_ths": list(self.dist_ths),
            "dist_th_tp": self.dist_th_tp,
            "min_recall": self.min_recall,
            "min_precision": self.min_precision,
            "max_boxes_per_sample": self.max_boxes_per_sample,
            "mean_ap_weight": self.mean_ap_weight,
        }


NUSCENES_DETECTION = DetectionConfig()


def class_agnostic_config(base: DetectionConfig = NUSCENES_DETECTION) -> DetectionConfig:
    """The config that evaluates every box as one class, `AGNOSTIC_CLASS` ("object").

    Range filtering still uses `base.class_range` per original class (done before relabelling);
    the returned config's own range for "object" is the largest class range.
    """
    return DetectionConfig(
        class_range={AGNOSTIC_CLASS: max(base.class_range.values())},
        dist_ths=base.dist_ths,
        dist_th_tp=base.dist_th_tp,
        min_recall=base.min_recall,
        min_precision=base.min_precision,
        max_boxes_per_sample=base.max_boxes_per_sample,
        mean_ap_weight=base.mean_ap_weight,
        undefined_tp_metrics={},
        orientation_period_rad=dict(base.orientation_period_rad),
    )


@dataclass(frozen=True)
class WaymoConfig:
    """Settings of the Waymo-style evaluation (3D IoU matching, AP and APH).

    Attributes:
        iou_thresholds: Class -> 3D IoU needed for a match (IoU >= threshold). Only these
            classes are evaluated.
        class_range: Class -> range in metres, as in the nuScenes protocol.
        max_boxes_per_sample: Most predictions a sample may have, counted before filtering.
    """

    iou_thresholds: Mapping[str, float] = field(default_factory=lambda: dict(WAYMO_IOU_THRESHOLDS))
    class_range: Mapping[str, float] = field(default_factory=lambda: dict(NUSCENES_CLASS_RANGE_M))
    max_boxes_per_sample: int = 500

    def __post_init__(self) -> None:
        unknown = set(self.iou_thresholds) - set(CLASSES)
        if unknown:
            raise EvaluationConfigError(f"iou_thresholds: unknown classes {sorted(unknown)}")
        bad = {k: v for k, v in self.iou_thresholds.items() if not 0 < v <= 1}
        if bad:
            raise EvaluationConfigError(f"iou_thresholds must be in (0, 1], got {bad}")

    @property
    def class_names(self) -> tuple[str, ...]:
        """The evaluated classes, in the order of `iou_thresholds`."""
        return tuple(self.iou_thresholds)

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly form."""
        return {
            "iou_thresholds": dict(self.iou_thresholds),
            "class_range": dict(self.class_range),
            "max_boxes_per_sample": self.max_boxes_per_sample,
        }
