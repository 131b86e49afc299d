"""Hand-built cases with known answers: no predictions, perfect predictions, one box, the
cone/barrier rules, and the AP / TP-error primitives (as the devkit's `test_algo.py`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cm3d_pipeline.classes import CLASSES
from cm3d_pipeline.evaluation.boxset import BoxSet
from cm3d_pipeline.evaluation.config import NUSCENES_DETECTION, DetectionConfig
from cm3d_pipeline.evaluation.errors import EvaluationConfigError
from cm3d_pipeline.evaluation.metrics import NELEM, MetricCurve, calc_ap, calc_tp, cummean
from cm3d_pipeline.evaluation.nuscenes import evaluate_detection

ATTR = {"pedestrian": "pedestrian.standing", "bicycle": "cycle.with_rider", "motorcycle": "cycle.with_rider",
        "traffic_cone": "", "barrier": ""}


def _scene(per_class: int = 3, samples: int = 4) -> BoxSet:
    rng = np.random.default_rng(0)
    names = [c for _ in range(samples) for c in CLASSES for _ in range(per_class)]
    n = len(names)
    index = np.repeat(np.arange(samples), n // samples)
    return BoxSet.create(
        [f"s{i}" for i in range(samples)], index, rng.uniform(-20, 20, (n, 3)), rng.uniform(0.5, 4, (n, 3)),
        rng.uniform(-3, 3, n), names, velocity=rng.normal(size=(n, 2)),
        attribute_name=[ATTR.get(c, "vehicle.moving") for c in names], num_pts=np.full(n, 5),
    )


def _as_predictions(gt: BoxSet, scores: np.ndarray) -> BoxSet:
    return BoxSet.create(gt.sample_tokens, gt.sample_index, gt.translation, gt.size_wlh, gt.yaw, gt.detection_name,
                         velocity=gt.velocity, detection_score=scores, attribute_name=gt.attribute_name)


def test_no_predictions_scores_zero():
    gt = _scene()
    metrics, _ = evaluate_detection(gt, gt.select(np.zeros(len(gt), bool)), NUSCENES_DETECTION)
    assert metrics.mean_ap == 0.0
    assert all(v == 1.0 for v in metrics.tp_errors.values())
    assert metrics.nd_score == 0.0


def test_perfect_predictions_score_one():
    gt = _scene()
    pred = _as_predictions(gt, np.random.default_rng(1).random(len(gt)))
    metrics, _ = evaluate_detection(gt, pred, NUSCENES_DETECTION)
    assert metrics.mean_ap == pytest.approx(1.0, abs=1e-12)  # (1 - 0.1) / 0.9 rounds to 1 + 4e-16
    assert all(v == pytest.approx(0.0, abs=1e-12) for v in metrics.tp_errors.values())
    assert metrics.nd_score == pytest.approx(1.0)
    assert math.isnan(metrics.label_tp_errors["traffic_cone"]["orient_err"])
    assert math.isnan(metrics.label_tp_errors["barrier"]["vel_err"])
    assert not math.isnan(metrics.label_tp_errors["barrier"]["orient_err"])


def test_one_box():
    gt = BoxSet.create(["s"], [0], [[1.0, 2.0, 0.0]], [[2.0, 4.0, 1.5]], [0.3], ["car"],
                       attribute_name=["vehicle.parked"], num_pts=[3])
    pred = BoxSet.create(["s"], [0], [[1.75, 2.0, 0.0]], [[2.0, 4.0, 1.5]], [0.3], ["car"],
                         detection_score=[0.9], attribute_name=["vehicle.parked"])
    metrics, _ = evaluate_detection(gt, pred, NUSCENES_DETECTION)
    assert metrics.label_aps["car"] == pytest.approx({0.5: 0.0, 1.0: 1.0, 2.0: 1.0, 4.0: 1.0})
    assert metrics.label_tp_errors["car"]["trans_err"] == 0.75
    assert metrics.mean_ap == pytest.approx(0.075)  # one class of ten, three thresholds of four
    assert metrics.label_aps["truck"][2.0] == 0.0  # classes without ground truth score 0


def test_barrier_yaw_has_a_half_turn_period():
    gt = BoxSet.create(["s"], [0, 0], [[0, 0, 0], [10, 0, 0]], np.ones((2, 3)), [0.0, 0.0], ["barrier", "car"],
                       attribute_name=["", "vehicle.parked"])
    pred = BoxSet.create(["s"], [0, 0], gt.translation, np.ones((2, 3)), [np.pi, np.pi], ["barrier", "car"],
                         detection_score=[0.5, 0.5], attribute_name=["", "vehicle.parked"])
    metrics, _ = evaluate_detection(gt, pred, NUSCENES_DETECTION)
    assert metrics.label_tp_errors["barrier"]["orient_err"] == pytest.approx(0.0, abs=1e-12)
    assert metrics.label_tp_errors["car"]["orient_err"] == pytest.approx(np.pi)


def test_sample_with_ground_truth_but_no_predictions_lowers_recall():
    gt = BoxSet.create(["a", "b"], [0, 1], [[0, 0, 0], [0, 0, 0]], np.ones((2, 3)), [0, 0], ["car", "car"])
    pred = BoxSet.create(["a", "b"], [0], [[0, 0, 0]], np.ones((1, 3)), [0], ["car"], detection_score=[1.0])
    curve = evaluate_detection(gt, pred, NUSCENES_DETECTION)[1][("car", 1.0)]
    assert curve.max_recall_ind == 50
    assert curve.precision[:51].tolist() == [1.0] * 51 and curve.precision[51:].tolist() == [0.0] * 50


def test_calc_ap_and_calc_tp_rules():
    ones = np.ones(NELEM)
    curve = MetricCurve(np.linspace(0, 1, NELEM), np.full(NELEM, 0.55), np.linspace(1, 0, NELEM),
                        0.5 * ones, ones, ones, ones, ones)
    assert calc_ap(curve, 0.1, 0.1) == pytest.approx(0.5)
    assert calc_tp(curve, 0.1, "trans_err") == 0.5
    assert calc_tp(curve, 1.0, "trans_err") == 1.0  # min recall above the highest recall
    assert calc_ap(MetricCurve.no_predictions(), 0.1, 0.1) == 0.0


def test_cummean_ignores_nan_and_all_nan_gives_ones():
    np.testing.assert_allclose(cummean(np.array([np.nan, 1.0, 3.0])), [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(cummean(np.array([np.nan, np.nan])), [1.0, 1.0])


def test_config_validation():
    with pytest.raises(EvaluationConfigError, match="dist_th_tp"):
        DetectionConfig(dist_ths=(0.5, 1.0), dist_th_tp=2.0)
    with pytest.raises(EvaluationConfigError, match="min_precision"):
        DetectionConfig(min_precision=1.0)
