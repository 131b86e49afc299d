"""Circle NMS per class, lane discretisation and the lane KD-tree."""

from __future__ import annotations

import numpy as np

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.labeling.config import NMS_THRESHOLDS_M2
from cm3d_pipeline.labeling.lanes import LaneIndex, discretise_lane, nearest_lane_yaw_bruteforce
from cm3d_pipeline.labeling.nms3d import circle_nms_indices, nms_3d
from cm3d_pipeline.sensors.records import Lane


def _boxes(classes, xs, ys, scores):
    n = len(classes)
    return boxes_table({"class": classes, "x": np.array(xs, float), "y": np.array(ys, float), "z": np.zeros(n),
                        "length": np.ones(n), "width": np.ones(n), "height": np.ones(n), "yaw": np.zeros(n),
                        "score": np.array(scores, float)})


def test_nms_suppresses_within_class_radius_only() -> None:
    boxes = _boxes(["car", "car", "car", "pedestrian", "pedestrian", "pedestrian", "bicycle"],
                   [0, 1.0, 3.0, 10, 10.3, 11, 0.5], [0, 0, 0, 0, 0, 0, 0], [0.5, 0.9, 0.4, 0.8, 0.7, 0.6, 0.3])
    kept = nms_3d(boxes, NMS_THRESHOLDS_M2)
    # car 1 m from a better car (1 < 4 m^2) goes; car at 3 m from the kept one (4 m^2 < 9) stays.
    assert kept.column("x").to_pylist() == [1.0, 3.0, 10.0, 11.0, 0.5]
    assert nms_3d(empty_boxes(), NMS_THRESHOLDS_M2).num_rows == 0
    assert nms_3d(boxes, {}).num_rows == boxes.num_rows  # classes without a threshold pass


def test_circle_nms_threshold_is_strict_and_ties_are_stable() -> None:
    xy = np.array([[0.0, 0.0], [2.0, 0.0], [0.5, 0.0]])
    assert circle_nms_indices(xy, np.array([1.0, 1.0, 1.0]), 4.0).tolist() == [0, 1]  # d^2 = 4 is not < 4
    assert circle_nms_indices(np.zeros((0, 2)), np.zeros(0), 1.0).tolist() == []


def test_discretise_lane_spacing_and_yaw() -> None:
    poses = discretise_lane(np.array([[0.0, 0, 0], [2.0, 0, 0], [2.0, 1.2, 0]]), 0.5)
    np.testing.assert_allclose(poses[:, 0], [0, 0.5, 1, 1.5, 2, 2, 2, 2])
    np.testing.assert_allclose(poses[:, 1], [0, 0, 0, 0, 0, 0.5, 1.0, 1.2])
    np.testing.assert_allclose(poses[:4, 2], 0.0)  # a pose on a vertex takes the outgoing segment
    np.testing.assert_allclose(poses[4:, 2], np.pi / 2)
    assert discretise_lane(np.array([[1.0, 1, 0], [1.0, 1, 0]])).shape == (0, 3)


def test_lane_index_matches_bruteforce_and_handles_empty_maps() -> None:
    rng = np.random.default_rng(0)
    lanes = [Lane(f"l{i}", "lane", np.cumsum(rng.normal(size=(12, 3)) * [3, 3, 0], axis=0) + rng.uniform(-50, 50, 3))
             for i in range(20)]
    index = LaneIndex.build(lanes)
    xy = rng.uniform(-60, 60, (200, 2))
    q = index.query(xy)
    yaw, dist = nearest_lane_yaw_bruteforce(lanes, xy)
    np.testing.assert_allclose(q.distance_m, dist, atol=1e-9)
    np.testing.assert_allclose(q.yaw_rad, yaw, atol=1e-9)
    assert set(q.lane.tolist()) <= set(range(20))
    empty = LaneIndex.build([]).query(xy[:3])
    assert np.all(np.isnan(empty.yaw_rad)) and np.all(np.isinf(empty.distance_m)) and len(LaneIndex.build([])) == 0
