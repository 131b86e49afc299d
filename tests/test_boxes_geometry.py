"""The internal box convention: corners, points-in-box, quaternions and transforms."""

from __future__ import annotations

import numpy as np
import pytest

from cm3d_pipeline.boxes import BOX_SCHEMA, barriers_from_nuscenes, barriers_to_nuscenes, box_corners, boxes_table, points_in_boxes
from cm3d_pipeline.geometry import (
    invert_transform, make_transform, matrix_to_quat, quat_to_matrix, quat_to_yaw, transform_points, yaw_to_quat,
)


def test_points_in_rotated_box() -> None:
    # A 4 x 2 x 1 box at (10, 5, 0.5) turned 90 degrees: it extends 2 m along y, 1 m along x.
    center, lwh, yaw = [[10.0, 5.0, 0.5]], [[4.0, 2.0, 1.0]], [np.pi / 2]
    pts = np.array([[10, 5, 0.5], [10, 6.9, 0.5], [10.9, 5, 0.5], [11.1, 5, 0.5], [10, 7.1, 0.5], [10, 5, 1.1]])
    np.testing.assert_array_equal(points_in_boxes(pts, center, lwh, yaw)[0], [True, True, True, False, False, False])


def test_points_in_boxes_chunking_is_exact() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-20, 20, (2000, 3))
    centers = rng.uniform(-15, 15, (37, 3))
    lwh = rng.uniform(1, 6, (37, 3))
    yaw = rng.uniform(-np.pi, np.pi, 37)
    full = points_in_boxes(pts, centers, lwh, yaw)
    np.testing.assert_array_equal(points_in_boxes(pts, centers, lwh, yaw, max_pairs=5000), full)
    assert full.any() and points_in_boxes(pts[:0], centers, lwh, yaw).shape == (37, 0)


def test_corners_are_inside_and_span_the_size() -> None:
    corners = box_corners([[1.0, 2.0, 3.0]], [[4.0, 2.0, 1.5]], [0.3])[0]
    assert points_in_boxes(corners * 0.999 + np.array([1.0, 2.0, 3.0]) * 0.001, [[1, 2, 3]], [[4, 2, 1.5]], [0.3]).all()
    assert np.ptp(corners[:, 2]) == pytest.approx(1.5)
    assert np.linalg.norm(corners[0, :2] - corners[1, :2]) == pytest.approx(4.0)  # front-left to rear-left is the length


def test_quaternion_round_trips_and_yaw_with_pitch() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-12)
    assert quat_to_yaw(yaw_to_quat(2.5)) == pytest.approx(2.5)
    # yaw 0.7, pitch 0.4, roll 0.3: the heading of the x axis stays 0.7 (2*atan2(z, w) would not).
    pitch = np.array([[np.cos(0.4), 0, np.sin(0.4)], [0, 1, 0], [-np.sin(0.4), 0, np.cos(0.4)]])
    roll = np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    R = quat_to_matrix(yaw_to_quat(0.7)) @ pitch @ roll
    q = matrix_to_quat(R)
    assert quat_to_yaw(q) == pytest.approx(0.7)
    assert 2 * np.arctan2(q[3], q[0]) != pytest.approx(0.7)


def test_transforms_invert_and_keep_extra_columns() -> None:
    T = make_transform(yaw_to_quat(0.5), [1.0, -2.0, 3.0])
    pts = np.array([[1.0, 2.0, 3.0, 0.25]], dtype=np.float32)
    back = transform_points(invert_transform(T), transform_points(T, pts))
    np.testing.assert_allclose(back, pts, atol=1e-5)
    assert back.dtype == np.float32 and back[0, 3] == np.float32(0.25)


def test_boxes_table_defaults_and_errors() -> None:
    table = boxes_table({"x": [1.0], "y": [2.0], "z": [3.0], "length": [4.0], "width": [2.0], "height": [1.0], "yaw": [0.0]})
    assert table.schema == BOX_SCHEMA and table.column("num_points").to_pylist() == [-1]
    with pytest.raises(ValueError, match="missing: yaw"):
        boxes_table({"x": [1.0], "y": [2.0], "z": [3.0], "length": [4.0], "width": [2.0], "height": [1.0]})
    with pytest.raises(ValueError, match="'class' has 2 rows, expected 1"):
        boxes_table({"x": [1.0], "y": [2.0], "z": [3.0], "length": [4.0], "width": [2.0], "height": [1.0], "yaw": [0.0], "class": ["a", "b"]})


def test_barriers_turn_a_quarter_at_the_nuscenes_edge_and_stay_the_same_rectangle() -> None:
    classes = ["barrier", "barrier", "car"]
    length, width, yaw = np.array([0.6, 2.3, 4.5]), np.array([2.1, 0.5, 1.8]), np.array([-0.4, 3.0, 1.0])
    l2, w2, y2 = barriers_from_nuscenes(classes, length, width, yaw)
    np.testing.assert_allclose(l2, [2.1, 2.3, 4.5])  # nuScenes-style barrier turned; cm3d-style one and the car kept
    np.testing.assert_allclose(w2, [0.6, 0.5, 1.8])
    np.testing.assert_allclose(y2, [-0.4 - np.pi / 2, 3.0, 1.0])
    centre = np.zeros((1, 3))
    a = box_corners(centre, np.array([[0.6, 2.1, 1.0]]), np.array([-0.4]))[0]
    b = box_corners(centre, np.array([[2.1, 0.6, 1.0]]), y2[:1])[0]
    assert np.allclose(np.sort(a, axis=0), np.sort(b, axis=0))
    back = barriers_to_nuscenes(classes, l2, w2, y2)  # every cm3d barrier leaves the nuScenes way round
    np.testing.assert_allclose(back[0], [0.6, 0.5, 4.5])
    np.testing.assert_allclose(np.angle(np.exp(1j * (back[2] - [-0.4, 3.0 + np.pi / 2, 1.0]))), 0.0, atol=1e-12)
    assert [len(v) for v in barriers_from_nuscenes([], [], [], [])] == [0, 0, 0]
