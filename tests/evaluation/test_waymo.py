"""Waymo-style AP and APH on hand-built cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cm3d_pipeline.evaluation.boxset import BoxSet
from cm3d_pipeline.evaluation.config import WaymoConfig
from cm3d_pipeline.evaluation.errors import EvaluationConfigError
from cm3d_pipeline.evaluation.waymo import ap_and_aph, envelope_ap, evaluate_waymo, heading_accuracy


def _boxes(xyz, yaw, names, scores=None, wlh=(2.0, 4.0, 1.5)):
    n = len(names)
    return BoxSet.create(["s"], np.zeros(n), np.asarray(xyz, float).reshape(n, 3), np.tile(wlh, (n, 1)),
                         yaw, names, detection_score=scores)


def test_perfect_predictions():
    gt = _boxes([[0, 0, 0], [10, 0, 0], [20, 0, 0]], [0.1, 1.0, -2.0], ["car", "pedestrian", "bicycle"])
    pred = _boxes(gt.translation, gt.yaw, ["car", "pedestrian", "bicycle"], [0.9, 0.8, 0.7])
    metrics = evaluate_waymo(gt, pred, WaymoConfig())
    for name in ("car", "pedestrian", "bicycle"):
        assert metrics.per_class[name].ap == pytest.approx(1.0)
        assert metrics.per_class[name].aph == pytest.approx(1.0)
    assert math.isnan(metrics.per_class["truck"].ap)  # no ground truth: left out of the mean
    assert metrics.mean_ap == pytest.approx(1.0)


def test_heading_weights_only_aph():
    square = (2.0, 2.0, 1.5)  # a quarter turn keeps the footprint, so only the heading differs
    gt = _boxes([[0, 0, 0], [10, 0, 0]], [0.0, 0.0], ["car", "car"], wlh=square)
    pred = _boxes(gt.translation, [np.pi, np.pi / 2], ["car", "car"], [0.9, 0.8], wlh=square)
    result = evaluate_waymo(gt, pred, WaymoConfig()).per_class["car"]
    assert result.ap == pytest.approx(1.0)
    # Heading accuracies 0 and 0.5: weighted TP 0 then 0.5 of 2 boxes, so precision_H 0.25 at
    # recall_H 0.25 and APH = 0.25 * 0.25.
    assert result.aph == pytest.approx(0.0625)


def test_class_iou_thresholds():
    # Shifted by 0.6 m along the 4 m length: IoU = 3.4 / 4.6 = 0.739 (car matches at 0.7);
    # shifted by 1.2 m: IoU = 2.8 / 5.2 = 0.538 (fails 0.7, passes 0.5).
    gt = _boxes([[0, 0, 0], [10, 0, 0]], [0.0, 0.0], ["car", "pedestrian"])
    near = _boxes([[0.6, 0, 0], [11.2, 0, 0]], [0.0, 0.0], ["car", "pedestrian"], [0.9, 0.9])
    metrics = evaluate_waymo(gt, near, WaymoConfig())
    assert metrics.per_class["car"].num_tp == 1 and metrics.per_class["pedestrian"].num_tp == 1
    far = _boxes([[1.2, 0, 0]], [0.0], ["car"], [0.9])
    assert evaluate_waymo(gt, far, WaymoConfig()).per_class["car"].ap == 0.0


def test_highest_iou_wins_and_duplicates_are_false_positives():
    gt = _boxes([[0, 0, 0]], [0.0], ["car"])
    pred = _boxes([[0.5, 0, 0], [0.1, 0, 0]], [0.0, 0.0], ["car", "car"], [0.9, 0.5])
    result = evaluate_waymo(gt, pred, WaymoConfig()).per_class["car"]
    assert result.num_tp == 1
    assert result.ap == pytest.approx(1.0)  # the first operating point already has recall 1


def test_envelope_ap_and_ties():
    assert envelope_ap(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])) == pytest.approx(0.5 + 0.5 * 2 / 3)
    tied = ap_and_aph(np.array([0.5, 0.5]), np.array([False, True]), np.array([0.0, 1.0]), 1)
    assert tied == (pytest.approx(0.5), pytest.approx(0.5))  # one operating point for equal scores
    assert all(math.isnan(v) for v in ap_and_aph(np.zeros(0), np.zeros(0, bool), np.zeros(0), 0))
    np.testing.assert_allclose(heading_accuracy(np.array([0.0, 3.0]), np.array([np.pi, -3.0])),
                               [0.0, 1 - (2 * np.pi - 6) / np.pi])


def test_config_rejects_unknown_classes():
    with pytest.raises(EvaluationConfigError, match="unknown classes"):
        WaymoConfig(iou_thresholds={"cyclist": 0.5})
