"""End to end: limit check, sample alignment, filtering and one protocol, from files or memory.

This is what `cm3d eval` and the evaluation assets call. The steps follow the devkit's
`DetectionEval`: the 500-box limit is checked on the raw predictions, the sample sets must
agree, ground truth and predictions are filtered (class ranges from the ego, `num_pts == 0`,
bike racks when given), then the protocol runs. Predictions of the class-agnostic class
"object" (LiDAR-only labels) are scored only by the class-agnostic protocol, within the largest
class range.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from cm3d_pipeline.classes import AGNOSTIC_CLASS
from cm3d_pipeline.evaluation.config import NUSCENES_DETECTION, DetectionConfig, WaymoConfig, class_agnostic_config
from cm3d_pipeline.evaluation.errors import EvaluationConfigError, EvaluationInputError
from cm3d_pipeline.evaluation.filters import FilterCounts, align_samples, check_box_limit, filter_boxes
from cm3d_pipeline.evaluation.loaders import LoadedBoxes, load_ground_truth, load_predictions
from cm3d_pipeline.evaluation.metrics import DetectionMetrics, MetricCurve
from cm3d_pipeline.evaluation.nuscenes import evaluate_class_agnostic, evaluate_detection
from cm3d_pipeline.evaluation.waymo import WaymoMetrics, evaluate_waymo

Protocol = Literal["nuscenes", "class-agnostic", "waymo"]
PROTOCOLS: tuple[str, ...] = ("nuscenes", "class-agnostic", "waymo")

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvaluationReport:
    """The result of one evaluation, with what was evaluated.

    Attributes:
        protocol: "nuscenes", "class-agnostic" or "waymo".
        metrics: `DetectionMetrics` (nuScenes, class-agnostic) or `WaymoMetrics`.
        num_samples: Samples evaluated.
        missing_samples: Ground-truth samples the predictions lacked (evaluated without them).
        gt_counts: Ground-truth boxes left after each filter.
        pred_counts: Predicted boxes left after each filter.
        config: The settings used, JSON-friendly.
        max_range: The extra range cap in metres, or None.
        curves: (class, threshold) -> MetricCurve for the distance protocols (PR plots), else None;
            not part of `to_dict`.
    """

    protocol: str
    metrics: DetectionMetrics | WaymoMetrics
    num_samples: int
    missing_samples: list[str]
    gt_counts: FilterCounts
    pred_counts: FilterCounts
    config: dict[str, object] = field(default_factory=dict)
    max_range: float | None = None
    curves: Mapping[tuple[str, float], MetricCurve] | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, object]:
        """The `cm3d eval` output document."""
        out: dict[str, object] = {"protocol": self.protocol}
        out.update(self.metrics.to_dict())
        out.update({
            "num_samples": self.num_samples,
            "missing_samples": list(self.missing_samples),
            "num_gt_boxes": self.gt_counts.to_dict(),
            "num_pred_boxes": self.pred_counts.to_dict(),
            "max_range": self.max_range,
            "config": self.config,
        })
        return out


def evaluate(
    gt: LoadedBoxes,
    pred: LoadedBoxes,
    *,
    protocol: Protocol = "nuscenes",
    config: DetectionConfig | WaymoConfig | None = None,
    allow_missing_samples: bool = False,
    max_range: float | None = None,
    bike_racks: Mapping[str, ArrayLike] | None = None,
    source: str = "predictions",
) -> EvaluationReport:
    """Evaluate loaded predictions against loaded ground truth.

    Args:
        gt: Ground truth with ego positions (`loaders.load_ground_truth`).
        pred: Predictions (`loaders.load_predictions`).
        protocol: Which evaluation to run.
        config: Settings; default `NUSCENES_DETECTION` or `WaymoConfig()` by protocol.
        allow_missing_samples: Evaluate the samples both sides list instead of raising.
        max_range: Optional extra range cap in metres for every class (e.g. 30).
        bike_racks: Optional sample token -> (K, 7) rack boxes [x, y, z, l, w, h, yaw]; the
            devkit's bike-rack filter needs these (from the map/database) and is skipped without.
        source: Name of the prediction file, for error messages.

    Raises:
        TooManyBoxesError, SampleMismatchError, EvaluationConfigError, EvaluationInputError (class-agnostic
            boxes under a per-class protocol).
    """
    if protocol not in PROTOCOLS:
        raise EvaluationConfigError(f"unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")
    if config is None:
        config = WaymoConfig() if protocol == "waymo" else NUSCENES_DETECTION
    if isinstance(config, WaymoConfig) != (protocol == "waymo"):
        raise EvaluationConfigError(f"protocol {protocol!r} cannot use a {type(config).__name__}")
    check_box_limit(pred.boxes, config.max_boxes_per_sample, source=source)
    agnostic = int(np.sum(pred.boxes.original_name == AGNOSTIC_CLASS))
    if agnostic and protocol != "class-agnostic":
        raise EvaluationInputError(source, f"{agnostic} boxes have the class-agnostic class {AGNOSTIC_CLASS!r} (LiDAR-only "
                                           f"labels, or a `cm3d export --class-agnostic` file): score them with "
                                           f"--protocol class-agnostic", field="detection_name")
    gt_boxes, pred_boxes, missing = align_samples(
        gt.boxes, pred.boxes, source=source, allow_missing=allow_missing_samples
    )
    if missing:
        logger.warning("%d ground-truth samples are missing from %s; evaluating the other %d",
                       len(missing), source, len(gt_boxes.sample_tokens))
    filt = {"max_range": max_range, "bike_racks": bike_racks}
    class_range = dict(config.class_range)
    if protocol == "class-agnostic":  # a box nothing classified is kept within the largest class range
        class_range[AGNOSTIC_CLASS] = class_agnostic_config(config).class_range[AGNOSTIC_CLASS]
    gt_boxes, gt_counts = filter_boxes(gt_boxes, gt.ego_positions, config.class_range, **filt)
    pred_boxes, pred_counts = filter_boxes(pred_boxes, gt.ego_positions, class_range, **filt)
    metrics: DetectionMetrics | WaymoMetrics
    curves = None
    if isinstance(config, WaymoConfig):
        metrics = evaluate_waymo(gt_boxes, pred_boxes, config)
    elif protocol == "class-agnostic":
        metrics, curves = evaluate_class_agnostic(gt_boxes, pred_boxes, config)
    else:
        metrics, curves = evaluate_detection(gt_boxes, pred_boxes, config)
    return EvaluationReport(
        protocol, metrics, len(gt_boxes.sample_tokens), missing, gt_counts, pred_counts, config.to_dict(), max_range, curves
    )


def evaluate_files(
    gt_path: str | Path,
    pred_path: str | Path,
    *,
    protocol: Protocol = "nuscenes",
    allow_missing_samples: bool = False,
    max_range: float | None = None,
) -> EvaluationReport:
    """Load both files and `evaluate` them; errors name the file at fault."""
    gt = load_ground_truth(gt_path)
    pred = load_predictions(pred_path)
    return evaluate(
        gt, pred, protocol=protocol, allow_missing_samples=allow_missing_samples, max_range=max_range,
        source=str(pred_path),
    )
