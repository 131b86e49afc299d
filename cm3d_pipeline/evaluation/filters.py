"""What is evaluated: sample alignment, the per-sample box limit, class ranges, points, bike racks.

These reproduce the devkit's `load_prediction` limit check, the sample-set assertion of
`DetectionEval.__init__` and `filter_eval_boxes` (distance first, then `num_pts == 0`, then bike
racks), vectorised.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cm3d_pipeline.boxes import points_in_boxes
from cm3d_pipeline.evaluation.boxset import BoxSet
from cm3d_pipeline.evaluation.config import BIKE_RACK_CLASSES
from cm3d_pipeline.evaluation.errors import (
    EvaluationConfigError,
    EvaluationInputError,
    SampleMismatchError,
    TooManyBoxesError,
)


@dataclass(frozen=True)
class FilterCounts:
    """Boxes left after each filter step (as the devkit's verbose output reports them)."""

    total: int
    after_range: int
    after_points: int
    after_bike_racks: int

    def to_dict(self) -> dict[str, int]:
        """JSON-friendly form."""
        return dict(self.__dict__)


def align_samples(
    gt: BoxSet, pred: BoxSet, *, source: str | Path = "predictions", allow_missing: bool = False
) -> tuple[BoxSet, BoxSet, list[str]]:
    """Check that predictions cover exactly the ground-truth samples.

    Args:
        gt: Ground truth; its `sample_tokens` are the evaluation samples.
        pred: Predictions.
        source: Prediction file name, for error messages.
        allow_missing: Evaluate only the samples both sets list instead of raising when the
            predictions lack some ground-truth samples.

    Returns:
        (gt, pred, missing): the ground truth restricted to the evaluated samples, the
        predictions unchanged, and the ground-truth tokens the predictions lack.

    Raises:
        SampleMismatchError: predictions name samples the ground truth lacks, or (unless
            `allow_missing`) ground-truth samples are missing from the predictions.
    """
    gt_tokens = set(gt.sample_tokens)
    pred_tokens = set(pred.sample_tokens)
    unknown = [t for t in pred.sample_tokens if t not in gt_tokens]
    missing = [t for t in gt.sample_tokens if t not in pred_tokens]
    if unknown or (missing and not allow_missing):
        raise SampleMismatchError(source, unknown=unknown, missing=missing)
    if missing:
        gt = gt.restrict_samples([t for t in gt.sample_tokens if t in pred_tokens])
    return gt, pred, missing


def check_box_limit(pred: BoxSet, limit: int, *, source: str | Path = "predictions") -> None:
    """Raise `TooManyBoxesError` for the first sample with more than `limit` boxes."""
    counts = pred.boxes_per_sample()
    over = np.flatnonzero(counts > limit)
    if len(over):
        raise TooManyBoxesError(source, pred.sample_tokens[over[0]], int(counts[over[0]]), limit)


def ego_distance_xy(boxes: BoxSet, ego_positions: Mapping[str, ArrayLike]) -> NDArray[np.float64]:
    """(N,) xy distance of each box centre from its sample's ego position, metres.

    Computed as the devkit does (`ego_translation = box - ego`, then sqrt of the summed squares
    of its x and y), so that the strict `<` range test agrees bit for bit.

    Raises:
        EvaluationInputError: a sample with boxes has no ego position.
    """
    table = np.full((len(boxes.sample_tokens), 3), np.nan)
    for i, token in enumerate(boxes.sample_tokens):
        if token in ego_positions:
            table[i] = np.asarray(ego_positions[token], dtype=np.float64).reshape(3)
    unknown = np.unique(boxes.sample_index[np.isnan(table[boxes.sample_index, 0])])
    if len(unknown):
        tokens = [boxes.sample_tokens[i] for i in unknown[:5]]
        raise EvaluationInputError("ego positions", f"no ego position for sample(s) {tokens}", field="ego_translation")
    rel = boxes.translation[:, :2] - table[boxes.sample_index, :2]
    return np.sqrt(rel[:, 0] ** 2 + rel[:, 1] ** 2)


def filter_boxes(
    boxes: BoxSet,
    ego_positions: Mapping[str, ArrayLike],
    class_range: Mapping[str, float],
    *,
    max_range: float | None = None,
    bike_racks: Mapping[str, ArrayLike] | None = None,
) -> tuple[BoxSet, FilterCounts]:
    """Keep the boxes the protocol evaluates, in their original order.

    A box is kept when its xy distance from the ego is `<` its class's range (and `<`
    `max_range` if given), it does not have `num_pts == 0` (predictions carry -1), and, for
    bicycles and motorcycles, its centre is not inside a bike rack of its sample.

    Args:
        boxes: Ground truth or predictions; the class used is `original_name`.
        ego_positions: Sample token -> ego position [x, y, z] in the global frame, metres.
        class_range: Class -> range in metres.
        max_range: Optional extra range cap for every class, metres.
        bike_racks: Optional sample token -> (K, 7) rack boxes [x, y, z, length, width,
            height, yaw] in the global frame. The devkit takes these from the database's
            `static_object.bicycle_rack` annotations; without them no rack filter is applied.

    Returns:
        The kept boxes and the counts after each step.

    Raises:
        EvaluationConfigError: a box's class has no range.
    """
    names = boxes.original_name
    unknown = sorted(set(np.unique(names).tolist()) - set(class_range))
    if unknown:
        raise EvaluationConfigError(f"no class range for class(es) {unknown}")
    uniq, inverse = np.unique(names, return_inverse=True)
    limit = np.array([float(class_range[u]) for u in uniq], dtype=np.float64)[inverse]
    dist = ego_distance_xy(boxes, ego_positions)
    keep = dist < limit
    if max_range is not None:
        keep &= dist < max_range
    after_range = int(keep.sum())
    keep &= boxes.num_pts != 0
    after_points = int(keep.sum())
    if bike_racks:
        keep &= ~_in_bike_rack(boxes, bike_racks)
    counts = FilterCounts(len(boxes), after_range, after_points, int(keep.sum()))
    return boxes.select(keep), counts


def _in_bike_rack(boxes: BoxSet, bike_racks: Mapping[str, ArrayLike]) -> NDArray[np.bool_]:
    """(N,) True for bicycles/motorcycles whose centre is inside (or on) a rack of their sample."""
    inside = np.zeros(len(boxes), dtype=bool)
    cycles = np.isin(boxes.original_name, BIKE_RACK_CLASSES)
    position = {token: i for i, token in enumerate(boxes.sample_tokens)}
    for token, rack_boxes in bike_racks.items():
        racks = np.asarray(rack_boxes, dtype=np.float64).reshape(-1, 7)
        sample = position.get(token)
        if sample is None or not len(racks):
            continue
        rows = np.flatnonzero(cycles & (boxes.sample_index == sample))
        if len(rows):
            hit = points_in_boxes(boxes.translation[rows], racks[:, :3], racks[:, 3:6], racks[:, 6])
            inside[rows] = hit.any(axis=0)
    return inside

