"""The nuScenes detection protocol: centre-distance matching and TP errors (the devkit's
`accumulate`), for every class and threshold at once, plus the class-agnostic variant.

Inputs are already filtered (see `filters`); `runner.evaluate_nuscenes` does both steps.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.evaluation.boxset import BoxSet
from cm3d_pipeline.evaluation.config import AGNOSTIC_CLASS, DetectionConfig, class_agnostic_config
from cm3d_pipeline.evaluation.matching import (
    greedy_match,
    neighbour_pairs,
    ranks_from_order,
    score_order,
    xy_distance,
)
from cm3d_pipeline.evaluation.metrics import DetectionMetrics, MetricCurve, curve_from_matches, summarize

Curves = dict[tuple[str, float], MetricCurve]


def gt_sample_of_pred(gt: BoxSet, pred: BoxSet) -> NDArray[np.int64]:
    """(P,) index into `gt.sample_tokens` of each prediction's sample, -1 if the GT lacks it."""
    position = {token: i for i, token in enumerate(gt.sample_tokens)}
    table = np.array([position.get(t, -1) for t in pred.sample_tokens], dtype=np.int64)
    return table[pred.sample_index] if len(pred) else np.zeros(0, dtype=np.int64)


def match_by_center_distance(
    gt: BoxSet, pred: BoxSet, class_names: Sequence[str], dist_ths: Sequence[float]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Greedy centre-distance matching of every class at every threshold.

    Args:
        gt: Ground truth (filtered).
        pred: Predictions (filtered); row order is the file order used for score ties.
        class_names: Classes to match; predictions of other classes stay unmatched.
        dist_ths: Thresholds in metres; a match needs xy distance < threshold.

    Returns:
        (order, matches): `order` (P,) prediction rows by descending score with the devkit's
        tie order; `matches` (T, P) matched GT row of each prediction row per threshold, -1 if none.
    """
    n_pred, n_gt, n_th = len(pred), len(gt), len(dist_ths)
    order = score_order(pred.detection_score)
    codes = {name: i for i, name in enumerate(class_names)}
    n_cls = max(len(codes), 1)
    pred_code = np.array([codes.get(n, -1) for n in pred.detection_name.tolist()], dtype=np.int64)
    gt_code = np.array([codes.get(n, -1) for n in gt.detection_name.tolist()], dtype=np.int64)
    pred_sample = gt_sample_of_pred(gt, pred)
    pred_group = np.where((pred_code >= 0) & (pred_sample >= 0), pred_sample * n_cls + pred_code, -1)
    gt_group = np.where(gt_code >= 0, gt.sample_index * n_cls + gt_code, -2)
    pair_pred, pair_gt = neighbour_pairs(
        pred.translation[:, :2], pred_group, gt.translation[:, :2], gt_group, max(dist_ths)
    )
    dist = xy_distance(gt.translation[pair_gt, :2], pred.translation[pair_pred, :2])
    rank = ranks_from_order(order)
    stacked = [(k, dist < th) for k, th in enumerate(dist_ths)]
    matches = greedy_match(
        np.concatenate([rank + k * n_pred for k in range(n_th)]),
        np.concatenate([pair_pred[m] + k * n_pred for k, m in stacked]),
        np.concatenate([pair_gt[m] + k * n_gt for k, m in stacked]),
        np.concatenate([dist[m] for _, m in stacked]),
        n_gt * n_th,
    ).reshape(n_th, n_pred)
    matches = np.where(matches >= 0, matches - np.arange(n_th)[:, None] * n_gt, -1)
    return order, matches


def match_errors(
    gt: BoxSet,
    pred: BoxSet,
    gt_rows: NDArray[np.int64],
    pred_rows: NDArray[np.int64],
    config: DetectionConfig,
    undefined_per_match: Mapping[str, tuple[str, ...]] | None = None,
) -> dict[str, NDArray[np.float64]]:
    """The five TP errors of matched pairs, as the devkit's `accumulate` computes them.

    Args:
        gt, pred: The box sets; `gt_rows[i]` is matched to `pred_rows[i]`.
        config: Gives the yaw period per ground-truth class (barrier: pi).
        undefined_per_match: Optional class -> metrics set to NaN for matches whose ground
            truth has that original class (used by the class-agnostic variant).

    Returns:
        TP metric name -> (M,) errors: xy centre distance (m), velocity L2 (m/s), 1 - aligned
        3D IoU of the sizes, absolute yaw difference (rad), 1 - attribute accuracy (NaN when
        the ground truth has no attribute).
    """
    g_size, p_size = gt.size_wlh[gt_rows], pred.size_wlh[pred_rows]
    inter = np.prod(np.minimum(g_size, p_size), axis=1)
    union = np.prod(g_size, axis=1) + np.prod(p_size, axis=1) - inter
    gt_class = gt.original_name[gt_rows]
    period = np.full(len(gt_rows), 2 * math.pi)
    for name, value in config.orientation_period_rad.items():
        period[gt_class == name] = value
    diff = (gt.yaw[gt_rows] - pred.yaw[pred_rows] + period / 2) % period - period / 2
    diff = np.where(diff > math.pi, diff - 2 * math.pi, diff)
    gt_attr = gt.attribute_name[gt_rows]
    attr_ok = (gt_attr == pred.attribute_name[pred_rows]).astype(np.float64)
    errors = {
        "trans_err": xy_distance(gt.translation[gt_rows, :2], pred.translation[pred_rows, :2]),
        "vel_err": xy_distance(gt.velocity[gt_rows], pred.velocity[pred_rows]),
        "scale_err": 1 - inter / union,
        "orient_err": np.abs(diff),
        "attr_err": np.where(gt_attr == "", np.nan, 1 - attr_ok),
    }
    for name, metrics in (undefined_per_match or {}).items():
        hit = gt_class == name
        for metric in metrics:
            errors[metric][hit] = np.nan
    return errors


def accumulate_all(
    gt: BoxSet,
    pred: BoxSet,
    config: DetectionConfig,
    *,
    undefined_per_match: Mapping[str, tuple[str, ...]] | None = None,
) -> Curves:
    """Metric curves for every class of `config` at every threshold (the devkit's step 1).

    Args:
        gt: Filtered ground truth.
        pred: Filtered predictions, in file order.
        config: Classes and thresholds.
        undefined_per_match: See `match_errors`.

    Returns:
        (class, threshold) -> `MetricCurve`.
    """
    order, matches = match_by_center_distance(gt, pred, config.class_names, config.dist_ths)
    ordered_names = pred.detection_name[order]
    curves: Curves = {}
    for name in config.class_names:
        rows = order[ordered_names == name]
        npos = int(np.count_nonzero(gt.detection_name == name))
        for k, th in enumerate(config.dist_ths):
            matched = matches[k, rows]
            is_tp = matched >= 0
            if npos == 0 or not is_tp.any():
                curves[(name, th)] = MetricCurve.no_predictions()
                continue
            errors = match_errors(gt, pred, matched[is_tp], rows[is_tp], config, undefined_per_match)
            curves[(name, th)] = curve_from_matches(is_tp, pred.detection_score[rows], npos, errors)
    return curves


def accumulate(gt: BoxSet, pred: BoxSet, class_name: str, dist_th: float) -> MetricCurve:
    """The curve of one class at one threshold (the devkit's `accumulate` signature).

    The yaw period follows the nuScenes table (barrier: pi).
    """
    config = DetectionConfig(class_range={class_name: math.inf}, dist_ths=(dist_th,), dist_th_tp=dist_th)
    return accumulate_all(gt, pred, config)[(class_name, dist_th)]


def evaluate_detection(gt: BoxSet, pred: BoxSet, config: DetectionConfig) -> tuple[DetectionMetrics, Curves]:
    """nuScenes metrics of filtered box sets: AP per class and threshold, TP errors, NDS."""
    curves = accumulate_all(gt, pred, config)
    return summarize(curves, config), curves


def evaluate_class_agnostic(
    gt: BoxSet, pred: BoxSet, config: DetectionConfig
) -> tuple[DetectionMetrics, Curves]:
    """Class-agnostic metrics: every box is class "object", matched by centre distance.

    AP is the nuScenes AP of the single class "object" averaged over `config.dist_ths`. The
    TP errors are computed over all matches, except that a metric undefined for the matched
    ground truth's own class (cone orientation, cone and barrier velocity and attribute) is
    left out of the average, and barrier yaw keeps its 180-degree period.

    Args:
        gt, pred: Filtered box sets with their real classes (range filtering is per class).
        config: The per-class config whose thresholds and rule tables apply.
    """
    agnostic = class_agnostic_config(config)
    curves = accumulate_all(
        gt.relabel(AGNOSTIC_CLASS),
        pred.relabel(AGNOSTIC_CLASS),
        agnostic,
        undefined_per_match=config.undefined_tp_metrics,
    )
    return summarize(curves, agnostic), curves
