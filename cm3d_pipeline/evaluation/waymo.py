"""Waymo-style detection metrics: 3D IoU matching, AP and heading-weighted APH.

What this computes (an approximation of the Waymo Open Dataset metric on nuScenes-format boxes):

- Per class, predictions in descending score (the nuScenes tie order) are matched greedily to
  the still-free ground-truth box of the same class and sample with the highest 3D IoU, if
  IoU >= the class threshold (0.7 vehicles, 0.5 pedestrians and cyclists). Waymo's own code
  matches per score cutoff with the Hungarian algorithm; greedy matching is the usual
  stand-in (KITTI, OpenPCDet) and equals it when boxes do not compete.
- AP is the area under the precision envelope (precision made monotone from the right) of the
  PR curve sampled once per distinct score, so tied scores form one operating point.
- APH does the same with every true positive weighted by its heading accuracy
  1 - |yaw difference| / pi (yaw difference wrapped to [0, pi]).
- Boxes are upright: yaw only (pitch and roll of the quaternions are ignored).
- Classes without ground truth have AP = NaN and are left out of the means.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.evaluation.boxset import BoxSet
from cm3d_pipeline.evaluation.config import WaymoConfig
from cm3d_pipeline.evaluation.iou import iou3d_pairs
from cm3d_pipeline.evaluation.matching import greedy_match, neighbour_pairs, ranks_from_order, score_order
from cm3d_pipeline.evaluation.nuscenes import gt_sample_of_pred


@dataclass(frozen=True)
class WaymoClassResult:
    """AP and APH of one class, with its IoU threshold and box counts."""

    iou_threshold: float
    ap: float
    aph: float
    num_gt: int
    num_pred: int
    num_tp: int


@dataclass(frozen=True)
class WaymoMetrics:
    """Per-class Waymo-style results and their means over classes that have ground truth."""

    per_class: Mapping[str, WaymoClassResult]

    @property
    def mean_ap(self) -> float:
        """mAP over classes with ground truth (NaN if none has any)."""
        return _nanmean([r.ap for r in self.per_class.values()])

    @property
    def mean_aph(self) -> float:
        """mAPH over classes with ground truth (NaN if none has any)."""
        return _nanmean([r.aph for r in self.per_class.values()])

    def to_dict(self) -> dict[str, object]:
        """The `cm3d eval --protocol waymo` output keys; NaN as None."""
        return {
            "mAP": _json(self.mean_ap),
            "mAPH": _json(self.mean_aph),
            "per_class_AP": {c: {str(r.iou_threshold): _json(r.ap)} for c, r in self.per_class.items()},
            "per_class_APH": {c: {str(r.iou_threshold): _json(r.aph)} for c, r in self.per_class.items()},
            "per_class_counts": {
                c: {"gt": r.num_gt, "pred": r.num_pred, "tp": r.num_tp} for c, r in self.per_class.items()
            },
        }


def heading_accuracy(yaw_gt: NDArray[np.float64], yaw_pred: NDArray[np.float64]) -> NDArray[np.float64]:
    """1 - |yaw difference| / pi, the difference wrapped to [0, pi]; 1 = same heading."""
    diff = np.abs((np.asarray(yaw_pred) - np.asarray(yaw_gt) + math.pi) % (2 * math.pi) - math.pi)
    return 1.0 - diff / math.pi


def envelope_ap(recall: NDArray[np.float64], precision: NDArray[np.float64]) -> float:
    """Area under the right-to-left running maximum of precision over recall steps from 0."""
    if not len(recall):
        return 0.0
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.diff(np.concatenate([[0.0], recall]))
    return float(np.sum(steps * envelope))


def ap_and_aph(
    scores: NDArray[np.float64], is_tp: NDArray[np.bool_], heading: NDArray[np.float64], npos: int
) -> tuple[float, float]:
    """AP and APH of predictions in descending-score order.

    Args:
        scores: (P,) scores, descending.
        is_tp: (P,) true positive flags.
        heading: (P,) heading accuracy of each true positive (ignored for false positives).
        npos: Number of ground-truth boxes; 0 gives (NaN, NaN).
    """
    if npos == 0:
        return math.nan, math.nan
    if not len(scores):
        return 0.0, 0.0
    tp = np.cumsum(is_tp)
    fp = np.cumsum(~is_tp)
    tp_h = np.cumsum(np.where(is_tp, heading, 0.0))
    cut = np.ones(len(scores), dtype=bool)
    cut[:-1] = scores[1:] != scores[:-1]  # one operating point per distinct score
    tp, fp, tp_h = tp[cut], fp[cut], tp_h[cut]
    n = tp + fp
    return envelope_ap(tp / npos, tp / n), envelope_ap(tp_h / npos, tp_h / n)


def _upright(boxes: BoxSet, rows: NDArray[np.int64]) -> NDArray[np.float64]:
    """(K, 7) [x, y, z, length, width, height, yaw] of the given rows."""
    s = boxes.size_wlh[rows]
    return np.column_stack([boxes.translation[rows], s[:, 1], s[:, 0], s[:, 2], boxes.yaw[rows]])


def match_class_by_iou(
    gt: BoxSet, pred: BoxSet, class_name: str, iou_threshold: float, rank: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Greedy 3D-IoU matching of one class.

    Returns:
        (pred_rows, matched, gt_rows): the class's prediction rows in rank order, the matched
        ground-truth row of each (-1 if none), and the class's ground-truth rows.
    """
    pred_rows = np.flatnonzero(pred.detection_name == class_name)
    pred_rows = pred_rows[np.argsort(rank[pred_rows], kind="stable")]
    gt_rows = np.flatnonzero(gt.detection_name == class_name)
    if not len(pred_rows) or not len(gt_rows):
        return pred_rows, np.full(len(pred_rows), -1, dtype=np.int64), gt_rows
    pb, gb = _upright(pred, pred_rows), _upright(gt, gt_rows)
    radius = (np.hypot(pb[:, 3], pb[:, 4]).max() + np.hypot(gb[:, 3], gb[:, 4]).max()) / 2
    sample = gt_sample_of_pred(gt, pred)[pred_rows]
    pi, gi = neighbour_pairs(pb[:, :2], sample, gb[:, :2], gt.sample_index[gt_rows], float(radius))
    iou = iou3d_pairs(pb[pi], gb[gi])
    ok = iou >= iou_threshold
    local_rank = np.arange(len(pred_rows), dtype=np.int64)
    matched = greedy_match(local_rank, pi[ok], gi[ok], -iou[ok], len(gt_rows))
    return pred_rows, np.where(matched >= 0, gt_rows[np.maximum(matched, 0)], -1), gt_rows


def evaluate_waymo(gt: BoxSet, pred: BoxSet, config: WaymoConfig) -> WaymoMetrics:
    """Waymo-style AP and APH per class of `config.iou_thresholds` on filtered box sets."""
    rank = ranks_from_order(score_order(pred.detection_score))
    per_class = {}
    for name, threshold in config.iou_thresholds.items():
        pred_rows, matched, gt_rows = match_class_by_iou(gt, pred, name, threshold, rank)
        is_tp = matched >= 0
        heading = np.zeros(len(pred_rows))
        heading[is_tp] = heading_accuracy(gt.yaw[matched[is_tp]], pred.yaw[pred_rows[is_tp]])
        ap, aph = ap_and_aph(pred.detection_score[pred_rows], is_tp, heading, len(gt_rows))
        per_class[name] = WaymoClassResult(threshold, ap, aph, len(gt_rows), len(pred_rows), int(is_tp.sum()))
    return WaymoMetrics(per_class)


def _nanmean(values: list[float]) -> float:
    arr = np.array(values, dtype=np.float64)
    return float(np.nanmean(arr)) if np.any(~np.isnan(arr)) else math.nan


def _json(value: float) -> float | None:
    return None if math.isnan(value) else float(value)
