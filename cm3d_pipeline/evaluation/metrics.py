"""Metric curves, AP, TP errors and NDS, as the nuScenes devkit computes them.

A `MetricCurve` is the devkit's `DetectionMetricData`: precision, confidence and the five TP
errors sampled at 101 recall points. Every step uses the same numpy calls on the same arrays as
`nuscenes.eval.detection.algo`, including `np.interp` on repeated recall and confidence values,
so the numbers agree to the last bit or close to it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.evaluation.config import TP_METRIC_LABELS, TP_METRICS, DetectionConfig

NELEM = 101  # recall sampling points, 0 % to 100 %


@dataclass(frozen=True, eq=False)
class MetricCurve:
    """Precision, confidence and TP errors of one class at one threshold, each (101,).

    `recall` is `linspace(0, 1, 101)`; the other arrays are sampled at those recalls. Beyond
    the highest recall reached, precision and confidence are 0.
    """

    recall: NDArray[np.float64]
    precision: NDArray[np.float64]
    confidence: NDArray[np.float64]
    trans_err: NDArray[np.float64]
    vel_err: NDArray[np.float64]
    scale_err: NDArray[np.float64]
    orient_err: NDArray[np.float64]
    attr_err: NDArray[np.float64]

    @classmethod
    def no_predictions(cls) -> MetricCurve:
        """The curve of a class with no ground truth or no match: precision 0, errors 1."""
        ones = np.ones(NELEM)
        return cls(np.linspace(0, 1, NELEM), np.zeros(NELEM), np.zeros(NELEM), ones, ones, ones, ones, ones)

    @property
    def max_recall_ind(self) -> int:
        """Index of the highest recall reached: the last bin with non-zero confidence (0 if none)."""
        non_zero = np.flatnonzero(self.confidence)
        return int(non_zero[-1]) if len(non_zero) else 0

    def tp_metric(self, name: str) -> NDArray[np.float64]:
        """The curve of one TP metric, by its devkit name (e.g. "trans_err")."""
        return getattr(self, name)

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-friendly form with the devkit's keys."""
        return {key: value.tolist() for key, value in self.__dict__.items()}


def cummean(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Cumulative mean ignoring NaNs; all-NaN input gives ones (the devkit's `cummean`)."""
    x = np.asarray(x, dtype=np.float64)
    if np.isnan(x).all():
        return np.ones(len(x))
    sum_vals = np.nancumsum(x)
    count_vals = np.cumsum(~np.isnan(x))
    return np.divide(sum_vals, count_vals, out=np.zeros_like(sum_vals), where=count_vals != 0)


def curve_from_matches(
    is_tp: NDArray[np.bool_],
    confidence: NDArray[np.float64],
    npos: int,
    errors: Mapping[str, NDArray[np.float64]],
) -> MetricCurve:
    """The metric curve of one class and threshold from its predictions in rank order.

    Args:
        is_tp: (P,) whether each prediction (in descending-score order) is a true positive.
        confidence: (P,) the predictions' scores, same order.
        npos: Number of ground-truth boxes of the class (> 0).
        errors: TP metric name -> (M,) errors of the M true positives, in the same order.

    Returns:
        The interpolated curve, or `MetricCurve.no_predictions()` if nothing matched.
    """
    if npos == 0 or not np.any(is_tp):
        return MetricCurve.no_predictions()
    tp = np.cumsum(is_tp.astype(np.int64)).astype(float)
    fp = np.cumsum((~is_tp).astype(np.int64)).astype(float)
    conf = np.asarray(confidence, dtype=np.float64)
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    rec_interp = np.linspace(0, 1, NELEM)
    prec = np.interp(rec_interp, rec, prec, right=0)
    conf_interp = np.interp(rec_interp, rec, conf, right=0)
    match_conf = conf[is_tp]
    resampled = {
        name: np.interp(conf_interp[::-1], match_conf[::-1], cummean(errors[name])[::-1])[::-1]
        for name in TP_METRICS
    }
    return MetricCurve(recall=rec_interp, precision=prec, confidence=conf_interp, **resampled)


def calc_ap(curve: MetricCurve, min_recall: float, min_precision: float) -> float:
    """Average precision over recalls > `min_recall`, precision shifted by `min_precision`."""
    prec = np.copy(curve.precision)[round(100 * min_recall) + 1:]
    prec -= min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def calc_tp(curve: MetricCurve, min_recall: float, metric_name: str) -> float:
    """Mean TP error over recalls > `min_recall` up to the highest recall; 1 if none."""
    first_ind = round(100 * min_recall) + 1
    last_ind = curve.max_recall_ind
    if last_ind < first_ind:
        return 1.0
    return float(np.mean(curve.tp_metric(metric_name)[first_ind: last_ind + 1]))


@dataclass(frozen=True)
class DetectionMetrics:
    """AP per class and threshold, TP errors per class, and the summaries built from them.

    Attributes:
        label_aps: Class -> threshold (m) -> AP.
        label_tp_errors: Class -> TP metric name -> error (NaN where undefined for the class).
        mean_ap_weight: Weight of mAP in NDS.
    """

    label_aps: Mapping[str, Mapping[float, float]]
    label_tp_errors: Mapping[str, Mapping[str, float]]
    mean_ap_weight: int = 5

    @property
    def mean_dist_aps(self) -> dict[str, float]:
        """Class -> AP averaged over thresholds."""
        return {name: float(np.mean(list(aps.values()))) for name, aps in self.label_aps.items()}

    @property
    def mean_ap(self) -> float:
        """mAP: mean over classes of the per-class mean over thresholds."""
        return float(np.mean(list(self.mean_dist_aps.values())))

    @property
    def tp_errors(self) -> dict[str, float]:
        """TP metric -> mean over classes, ignoring NaN (NaN only if every class is NaN)."""
        out = {}
        for metric in TP_METRICS:
            values = np.array([errs[metric] for errs in self.label_tp_errors.values()], dtype=np.float64)
            out[metric] = float(np.nanmean(values)) if np.any(~np.isnan(values)) else math.nan
        return out

    @property
    def tp_scores(self) -> dict[str, float]:
        """TP metric -> max(0, 1 - error)."""
        return {metric: max(0.0, 1.0 - err) for metric, err in self.tp_errors.items()}

    @property
    def nd_score(self) -> float:
        """NDS = (w mAP + sum of the five TP scores) / (w + 5)."""
        total = float(self.mean_ap_weight * self.mean_ap + np.sum(list(self.tp_scores.values())))
        return total / float(self.mean_ap_weight + len(self.tp_scores))

    def to_dict(self) -> dict[str, object]:
        """The `cm3d eval` output keys; thresholds as strings ("0.5"), NaN as None."""
        tp_errors = self.tp_errors
        out: dict[str, object] = {"mAP": self.mean_ap, "NDS": self.nd_score}
        out.update({TP_METRIC_LABELS[m]: _json_float(tp_errors[m]) for m in TP_METRICS})
        out["per_class_AP"] = {
            name: {str(float(th)): ap for th, ap in aps.items()} for name, aps in self.label_aps.items()
        }
        out["per_class_tp_errors"] = {
            name: {m: _json_float(v) for m, v in errs.items()} for name, errs in self.label_tp_errors.items()
        }
        out["mean_dist_aps"] = self.mean_dist_aps
        out["tp_errors"] = {m: _json_float(v) for m, v in tp_errors.items()}
        out["tp_scores"] = self.tp_scores
        return out


def summarize(curves: Mapping[tuple[str, float], MetricCurve], config: DetectionConfig) -> DetectionMetrics:
    """AP for every class and threshold, TP errors at `config.dist_th_tp` (the devkit's step 2).

    Args:
        curves: (class, threshold) -> curve for every class of `config` and every threshold.
        config: Classes, thresholds, min recall/precision and the undefined-TP-metric table.
    """
    label_aps: dict[str, dict[float, float]] = {}
    label_tp: dict[str, dict[str, float]] = {}
    for name in config.class_names:
        label_aps[name] = {
            th: calc_ap(curves[(name, th)], config.min_recall, config.min_precision) for th in config.dist_ths
        }
        undefined = config.undefined_tp_metrics.get(name, ())
        curve = curves[(name, config.dist_th_tp)]
        label_tp[name] = {
            m: math.nan if m in undefined else calc_tp(curve, config.min_recall, m) for m in TP_METRICS
        }
    return DetectionMetrics(label_aps, label_tp, config.mean_ap_weight)


def _json_float(value: float) -> float | None:
    return None if math.isnan(value) else float(value)
