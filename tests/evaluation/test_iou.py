"""Rotated BEV IoU and 3D IoU against shapely polygons and hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from cm3d_pipeline.evaluation.iou import (
    bev_corners,
    bev_intersection_pairs,
    bev_iou_matrix,
    bev_iou_pairs,
    iou3d_matrix,
    iou3d_pairs,
)

shapely_geometry = pytest.importorskip("shapely.geometry")


def _random_boxes(rng, n, spread=2.0):
    return np.column_stack([rng.uniform(-spread, spread, (n, 2)), rng.uniform(0.2, 5, (n, 2)),
                            rng.uniform(-4, 4, n)])


def test_bev_iou_equals_shapely_on_random_and_degenerate_pairs():
    rng = np.random.default_rng(0)
    a, b = _random_boxes(rng, 1500), _random_boxes(rng, 1500)
    b[:30] = a[:30]  # identical
    b[30:60] = a[30:60] + [0, 0, 0, 0, np.pi / 2]  # same centre, quarter turn
    b[60:90] = a[60:90] * [1, 1, 0.5, 0.5, 1]  # contained
    b[90:120] = a[90:120] + np.column_stack([a[90:120, 2], np.zeros((30, 4))])  # edge contact or overlap
    b[120:150] = a[120:150] + [50, 0, 0, 0, 0]  # far apart
    ca, cb = bev_corners(a), bev_corners(b)
    expected = []
    for pa, pb in zip(ca, cb):
        pa, pb = shapely_geometry.Polygon(pa), shapely_geometry.Polygon(pb)
        expected.append(pa.intersection(pb).area / pa.union(pb).area)
    np.testing.assert_allclose(bev_iou_pairs(a, b), expected, atol=1e-9)


def test_known_values():
    unit = np.array([[0.0, 0.0, 2.0, 1.0, 0.0]])
    assert bev_iou_pairs(unit, unit)[0] == pytest.approx(1.0)
    half = unit + [[1.0, 0, 0, 0, 0]]
    assert bev_iou_pairs(unit, half)[0] == pytest.approx(1 / 3)
    square = np.array([[0.0, 0.0, 2.0, 2.0, 0.0]])
    turned = square + [[0, 0, 0, 0, np.pi / 4]]
    assert bev_intersection_pairs(square, turned)[0] == pytest.approx(8 * (np.sqrt(2) - 1))
    far = np.array([[1e4, -3e3, 2.0, 1.0, 0.7]])
    assert bev_iou_pairs(far, far)[0] == pytest.approx(1.0, abs=1e-9)


def test_3d_iou_uses_height_overlap():
    box = np.array([[0.0, 0.0, 1.0, 4.0, 2.0, 2.0, 0.3]])
    assert iou3d_pairs(box, box)[0] == pytest.approx(1.0)
    up = box + [[0, 0, 1.0, 0, 0, 0, 0]]  # half the height overlaps
    assert iou3d_pairs(box, up)[0] == pytest.approx(1 / 3)
    assert iou3d_pairs(box, box + [[0, 0, 5.0, 0, 0, 0, 0]])[0] == 0.0


def test_matrices_equal_pairs():
    rng = np.random.default_rng(1)
    a, b = _random_boxes(rng, 60, spread=8), _random_boxes(rng, 45, spread=8)
    ii, jj = np.meshgrid(np.arange(60), np.arange(45), indexing="ij")
    expected = bev_iou_pairs(a[ii.ravel()], b[jj.ravel()]).reshape(60, 45)
    np.testing.assert_allclose(bev_iou_matrix(a, b, chunk=7), expected)
    a3 = np.column_stack([a[:, :2], rng.uniform(0, 1, 60), a[:, 2:4], rng.uniform(1, 2, 60), a[:, 4]])
    b3 = np.column_stack([b[:, :2], rng.uniform(0, 1, 45), b[:, 2:4], rng.uniform(1, 2, 45), b[:, 4]])
    np.testing.assert_allclose(iou3d_matrix(a3, b3), iou3d_pairs(a3[ii.ravel()], b3[jj.ravel()]).reshape(60, 45))
    assert bev_iou_matrix(a[:0], b).shape == (0, 45)
