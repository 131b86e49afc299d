"""Our evaluator against the official nuScenes devkit on the same boxes.

Every number (mAP, NDS, each AP, each TP error, every point of every metric curve) must agree to
1e-9 on seeded synthetic cases with realistic noise: ties in scores, empty samples, samples with
ground truth but no predictions, pitch and roll, boxes beyond the class ranges and without
points, bike racks, every class.

The devkit is a test dependency only. Its `filter_eval_boxes` needs a database (`NuScenes`);
`devkit_filter` below repeats its three steps with the same devkit primitives (`ego_dist`,
`num_pts`, `points_in_box` on `Box`), taking ego positions and bike racks as arguments.
"""

from __future__ import annotations

import math
import random
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

pytest.importorskip("nuscenes", reason="nuscenes-devkit is needed for the cross-checks")

from nuscenes.eval.common.config import config_factory  # noqa: E402
from nuscenes.eval.common.data_classes import EvalBoxes  # noqa: E402
from nuscenes.eval.common.utils import center_distance, quaternion_yaw  # noqa: E402
from nuscenes.eval.detection.algo import accumulate as dk_accumulate  # noqa: E402
from nuscenes.eval.detection.algo import calc_ap, calc_tp  # noqa: E402
from nuscenes.eval.detection.data_classes import (  # noqa: E402
    DetectionBox,
    DetectionMetricDataList,
    DetectionMetrics,
)
from nuscenes.utils.data_classes import Box  # noqa: E402
from nuscenes.utils.geometry_utils import points_in_box  # noqa: E402
from pyquaternion import Quaternion  # noqa: E402

from cm3d_pipeline.classes import CLASSES  # noqa: E402
from cm3d_pipeline.evaluation.boxset import BoxSet, yaw_from_quaternions
from cm3d_pipeline.evaluation.config import NUSCENES_DETECTION
from cm3d_pipeline.evaluation.filters import filter_boxes
from cm3d_pipeline.evaluation.loaders import parse_ground_truth, parse_predictions
from cm3d_pipeline.evaluation.metrics import summarize
from cm3d_pipeline.evaluation.nuscenes import accumulate, evaluate_class_agnostic, evaluate_detection
from cm3d_pipeline.evaluation.runner import evaluate
from cm3d_pipeline.evaluation.synthetic import SyntheticOptions, synthetic_case

TOL = 1e-9
TP_METRICS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")


def devkit_boxes(doc: dict[str, Any], ego_positions: dict[str, list[float]]) -> EvalBoxes:
    """`EvalBoxes` of a results/GT document; ego_translation = box - ego, as `add_center_dist`."""
    boxes = EvalBoxes()
    for token, records in doc["results"].items():
        ego = ego_positions[token]
        boxes.add_boxes(token, [
            DetectionBox(
                sample_token=token,
                translation=tuple(r["translation"]),
                size=tuple(r["size"]),
                rotation=tuple(r["rotation"]),
                velocity=tuple(np.nan if v is None else v for v in r["velocity"]),
                ego_translation=tuple(r["translation"][i] - ego[i] for i in range(3)),
                num_pts=int(r.get("num_pts", -1)),
                detection_name=r["detection_name"],
                detection_score=float(r.get("detection_score", -1.0)),
                attribute_name=r["attribute_name"],
            )
            for r in records
        ])
    return boxes


def devkit_filter(boxes: EvalBoxes, class_range: dict[str, float], bike_racks: dict[str, np.ndarray]) -> EvalBoxes:
    """The devkit's `filter_eval_boxes` without the database: distance, points, bike racks."""
    for token in boxes.sample_tokens:
        kept = [b for b in boxes[token] if b.ego_dist < class_range[b.detection_name]]
        kept = [b for b in kept if not b.num_pts == 0]
        racks = [
            Box(list(r[:3]), [r[4], r[3], r[5]], Quaternion(axis=[0, 0, 1], angle=r[6]))
            for r in bike_racks.get(token, ())
        ]
        filtered = []
        for b in kept:
            if b.detection_name in ["bicycle", "motorcycle"]:
                in_rack = any(
                    np.sum(points_in_box(rack, np.expand_dims(np.array(b.translation), axis=1))) > 0
                    for rack in racks
                )
                if not in_rack:
                    filtered.append(b)
            else:
                filtered.append(b)
        boxes.boxes[token] = filtered
    return boxes


def devkit_evaluate(gt: EvalBoxes, pred: EvalBoxes, cfg=None) -> tuple[DetectionMetrics, DetectionMetricDataList]:
    """`DetectionEval.evaluate` on already filtered boxes (its step 1 and step 2, verbatim)."""
    cfg = cfg or config_factory("detection_cvpr_2019")
    mdl = DetectionMetricDataList()
    for class_name in cfg.class_names:
        for dist_th in cfg.dist_ths:
            mdl.set(class_name, dist_th, dk_accumulate(gt, pred, class_name, cfg.dist_fcn_callable, dist_th))
    metrics = DetectionMetrics(cfg)
    for class_name in cfg.class_names:
        for dist_th in cfg.dist_ths:
            ap = calc_ap(mdl[(class_name, dist_th)], cfg.min_recall, cfg.min_precision)
            metrics.add_label_ap(class_name, dist_th, ap)
        for metric_name in TP_METRICS:
            metric_data = mdl[(class_name, cfg.dist_th_tp)]
            if class_name in ["traffic_cone"] and metric_name in ["attr_err", "vel_err", "orient_err"]:
                tp = np.nan
            elif class_name in ["barrier"] and metric_name in ["attr_err", "vel_err"]:
                tp = np.nan
            else:
                tp = calc_tp(metric_data, cfg.min_recall, metric_name)
            metrics.add_label_tp(class_name, metric_name, tp)
    return metrics, mdl


@pytest.fixture(scope="session")
def devkit() -> SimpleNamespace:
    """The reference: `boxes(doc, egos)`, `filter(boxes, ranges, racks)`, `evaluate(gt, pred)`, `config`."""
    return SimpleNamespace(
        boxes=devkit_boxes, filter=devkit_filter, evaluate=devkit_evaluate,
        config=config_factory("detection_cvpr_2019"),
    )


def _close(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or abs(a - b) <= TOL


def _assert_metrics_equal(ours, theirs, classes=CLASSES) -> None:
    assert abs(ours.mean_ap - theirs.mean_ap) <= TOL
    assert abs(ours.nd_score - theirs.nd_score) <= TOL
    for metric, value in theirs.tp_errors.items():
        assert _close(ours.tp_errors[metric], value), metric
    for name in classes:
        for th in (0.5, 1.0, 2.0, 4.0):
            assert abs(ours.label_aps[name][th] - theirs.get_label_ap(name, th)) <= TOL, (name, th)
        for metric in TP_METRICS:
            assert _close(ours.label_tp_errors[name][metric], theirs.get_label_tp(name, metric)), (name, metric)


def _assert_curves_equal(ours, theirs) -> None:
    for key, md in theirs.md.items():
        curve = ours[key]
        for field in ("recall", "precision", "confidence") + TP_METRICS:
            np.testing.assert_allclose(getattr(curve, field), getattr(md, field), rtol=0, atol=TOL,
                                       err_msg=f"{key} {field}")


def _run_both(case, devkit, *, with_racks: bool):
    racks = case.bike_racks if with_racks else {}
    report = evaluate(parse_ground_truth(case.gt_doc), parse_predictions(case.pred_doc), bike_racks=racks)
    egos = case.gt_doc["ego_translation"]
    gt = devkit.filter(devkit.boxes(case.gt_doc, egos), devkit.config.class_range, racks)
    pred = devkit.filter(devkit.boxes(case.pred_doc, egos), devkit.config.class_range, racks)
    return report, gt, pred


@pytest.mark.parametrize("seed", range(12))
def test_full_protocol_equals_devkit(seed, devkit):
    case = synthetic_case(seed, SyntheticOptions(round_scores=seed % 2 == 1))
    report, gt, pred = _run_both(case, devkit, with_racks=True)
    theirs, _ = devkit.evaluate(gt, pred)
    assert report.gt_counts.after_bike_racks == len(gt.all)
    assert report.pred_counts.after_bike_racks == len(pred.all)
    assert report.metrics.mean_ap > 0.05  # the case is not degenerate
    _assert_metrics_equal(report.metrics, theirs)


@pytest.mark.parametrize("seed", [100, 101, 102])
def test_every_curve_point_equals_devkit(seed, devkit):
    case = synthetic_case(seed, SyntheticOptions(round_scores=True, num_samples=15))
    gt_loaded, pred_loaded = parse_ground_truth(case.gt_doc), parse_predictions(case.pred_doc)
    egos, ranges = gt_loaded.ego_positions, NUSCENES_DETECTION.class_range
    gt_set = filter_boxes(gt_loaded.boxes, egos, ranges)[0]
    pred_set = filter_boxes(pred_loaded.boxes, egos, ranges)[0]
    _, curves = evaluate_detection(gt_set, pred_set, NUSCENES_DETECTION)
    _, gt, pred = _run_both(case, devkit, with_racks=False)
    _, theirs = devkit.evaluate(gt, pred)
    _assert_curves_equal(curves, theirs)


def test_without_bike_racks_both_skip_the_rack_filter(devkit):
    case = synthetic_case(7, SyntheticOptions(num_samples=30))
    assert case.bike_racks, "the case should have racks for this test to mean something"
    report, gt, pred = _run_both(case, devkit, with_racks=False)
    assert report.gt_counts.after_bike_racks == report.gt_counts.after_points
    _assert_metrics_equal(report.metrics, devkit.evaluate(gt, pred)[0])


def test_max_range_equals_devkit_with_capped_class_ranges(devkit):
    case = synthetic_case(9, SyntheticOptions(num_samples=25))
    report = evaluate(parse_ground_truth(case.gt_doc), parse_predictions(case.pred_doc), max_range=30.0)
    egos = case.gt_doc["ego_translation"]
    capped = {name: min(r, 30.0) for name, r in devkit.config.class_range.items()}
    gt = devkit.filter(devkit.boxes(case.gt_doc, egos), capped, {})
    pred = devkit.filter(devkit.boxes(case.pred_doc, egos), capped, {})
    _assert_metrics_equal(report.metrics, devkit.evaluate(gt, pred)[0])


def test_class_agnostic_ap_equals_devkit_with_one_class(devkit):
    """All boxes relabelled to one devkit class: same AP, ATE and ASE (AOE/AVE/AAE rules differ)."""
    case = synthetic_case(3, SyntheticOptions(num_samples=25))
    report = evaluate(parse_ground_truth(case.gt_doc), parse_predictions(case.pred_doc), protocol="class-agnostic")
    _, gt, pred = _run_both(case, devkit, with_racks=False)
    for boxes in (gt, pred):
        for b in boxes.all:
            b.detection_name = "car"
    theirs, _ = devkit.evaluate(gt, pred)
    ours = report.metrics
    for th in (0.5, 1.0, 2.0, 4.0):
        assert abs(ours.label_aps["object"][th] - theirs.get_label_ap("car", th)) <= TOL
    for metric in ("trans_err", "scale_err"):
        assert abs(ours.label_tp_errors["object"][metric] - theirs.get_label_tp("car", metric)) <= TOL


def test_class_agnostic_matches_across_classes():
    """Predictions with the wrong class: per-class mAP 0, class-agnostic AP 1."""
    n = 6
    gt = BoxSet.create(["a"], np.zeros(n), np.arange(n * 3.0).reshape(n, 3) * 10, np.ones((n, 3)), np.zeros(n),
                       ["car"] * n, attribute_name=["vehicle.parked"] * n)
    pred = BoxSet.create(["a"], np.zeros(n), gt.translation, np.ones((n, 3)), np.zeros(n), ["truck"] * n,
                         detection_score=np.linspace(0.2, 0.9, n), attribute_name=["vehicle.parked"] * n)
    assert evaluate_detection(gt, pred, NUSCENES_DETECTION)[0].mean_ap == 0.0
    agnostic, _ = evaluate_class_agnostic(gt, pred, NUSCENES_DETECTION)
    assert agnostic.mean_ap == pytest.approx(1.0)
    assert agnostic.tp_errors["trans_err"] == 0.0


def _devkit_unit_test_records(nprng, pyrng, nsamples, ngt, npred, name):
    """The generator of the devkit's `tests/test_algo.py::TestAlgo._mock_results`, same draw order."""
    relevant = {
        "pedestrian": ["pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"],
        "bicycle": ["cycle.with_rider", "cycle.without_rider"],
        "motorcycle": ["cycle.with_rider", "cycle.without_rider"],
        **{c: ["vehicle.moving", "vehicle.parked", "vehicle.stopped"]
           for c in ["car", "bus", "construction_vehicle", "trailer", "truck"]},
    }.get(name, [])
    sets = []
    for n, spread in ((ngt, 15), (npred, 10)):
        rows = []
        for sample in range(nsamples):
            for _ in range(n):
                xy = nprng.rand(2) * spread
                size, rotation, velocity = nprng.rand(3) * 4, nprng.rand(4), nprng.rand(3)[:2] * 4
                score = pyrng.random()
                attribute = relevant[nprng.randint(0, len(relevant))] if relevant else ""
                ego = (pyrng.random() * 10, 0, 0)
                rows.append((sample, (xy[0], xy[1], 0.0), size, rotation, velocity, score, attribute, ego))
        sets.append(rows)
    return sets


def test_devkit_unit_test_nds_is_reproduced(devkit):
    """The devkit's `test_algo.py::test_nd_score` pins NDS 0.08606662159639042 (seed 42, 30 samples,
    3 GT and 25 predictions per class; note it accumulates every threshold at 2 m)."""
    nprng, pyrng = np.random.RandomState(42), random.Random(42)
    ours, theirs = {}, DetectionMetricDataList()
    for name in devkit.config.class_names:
        gt_rows, pred_rows = _devkit_unit_test_records(nprng, pyrng, 30, 3, 25, name)
        sets, dk_sets = [], []
        for rows in (gt_rows, pred_rows):
            sets.append(BoxSet.create(
                [str(i) for i in range(30)], [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows],
                yaw_from_quaternions(np.array([r[3] for r in rows])), [name] * len(rows),
                velocity=[r[4] for r in rows], detection_score=[r[5] for r in rows],
                attribute_name=[r[6] for r in rows],
            ))
            boxes = EvalBoxes()
            for r in rows:
                boxes.add_boxes(str(r[0]), [DetectionBox(
                    sample_token=str(r[0]), translation=r[1], size=tuple(r[2]), rotation=tuple(r[3]),
                    velocity=tuple(r[4]), detection_name=name, detection_score=r[5], attribute_name=r[6],
                    ego_translation=r[7])])
            dk_sets.append(boxes)
        curve = accumulate(sets[0], sets[1], name, 2.0)
        for th in devkit.config.dist_ths:
            ours[(name, th)] = curve
            theirs.set(name, th, dk_accumulate(dk_sets[0], dk_sets[1], name, center_distance, 2))
    ours_metrics = summarize(ours, NUSCENES_DETECTION)
    dk_metrics = DetectionMetrics(devkit.config)
    for (name, th), md in theirs.md.items():
        dk_metrics.add_label_ap(name, th, calc_ap(md, 0.1, 0.1))
        if th == 2.0:
            for metric in TP_METRICS:
                undefined = NUSCENES_DETECTION.undefined_tp_metrics.get(name, ())
                dk_metrics.add_label_tp(name, metric, np.nan if metric in undefined else calc_tp(md, 0.1, metric))
    assert dk_metrics.nd_score == 0.08606662159639042  # the generator is the devkit's
    assert abs(ours_metrics.nd_score - 0.08606662159639042) <= 1e-12
    _assert_curves_equal(ours, theirs)


def test_yaw_of_tilted_and_unnormalised_quaternions_equals_devkit():
    rng = np.random.default_rng(5)
    q = rng.normal(size=(500, 4)) * rng.uniform(0.1, 3, (500, 1))  # pitch, roll and non-unit norms
    theirs = np.array([quaternion_yaw(Quaternion(v)) for v in q])
    np.testing.assert_allclose(yaw_from_quaternions(q), theirs, atol=1e-12)
    assert yaw_from_quaternions(np.zeros((1, 4)))[0] == quaternion_yaw(Quaternion(np.zeros(4)))


def test_equal_scores_follow_the_devkit_tie_order(devkit):
    """All scores equal: the later prediction in the file is served first; reversing the file changes AP."""
    gt = {"results": {"s": [_record([0, 0, 0])]}, "ego_translation": {"s": [0, 0, 0]}}
    pred = {"results": {"s": [_record([1.5, 0, 0], 0.5), _record([0.2, 0, 0], 0.5)]}}
    flipped = {"results": {"s": pred["results"]["s"][::-1]}}
    results = []
    for doc in (pred, flipped):
        report = evaluate(parse_ground_truth(gt), parse_predictions(doc))
        theirs, _ = devkit.evaluate(devkit.boxes(gt, gt["ego_translation"]), devkit.boxes(doc, gt["ego_translation"]))
        _assert_metrics_equal(report.metrics, theirs)
        results.append(report.metrics.label_tp_errors["car"]["trans_err"])
    assert results[0] == pytest.approx(0.2) and results[1] == pytest.approx(1.5)


def _record(xyz, score=-1.0, name="car"):
    return {"translation": list(map(float, xyz)), "size": [1.8, 4.5, 1.5], "rotation": [1.0, 0.0, 0.0, 0.0],
            "velocity": [0.0, 0.0], "detection_name": name, "detection_score": score,
            "attribute_name": "vehicle.parked", "num_pts": 10}
