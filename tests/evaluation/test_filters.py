"""Sample alignment, the 500-box limit, class ranges, point and bike-rack filters."""

from __future__ import annotations

import numpy as np
import pytest

from cm3d_pipeline.evaluation.boxset import BoxSet
from cm3d_pipeline.evaluation.config import NUSCENES_CLASS_RANGE_M
from cm3d_pipeline.evaluation.errors import SampleMismatchError, TooManyBoxesError
from cm3d_pipeline.evaluation.filters import align_samples, check_box_limit, filter_boxes

EGO = {"s": [100.0, 200.0, 1.0]}


def _at(xs, names, num_pts=None, tokens=("s",)):
    n = len(xs)
    xyz = np.column_stack([np.asarray(xs, float) + 100.0, np.full(n, 200.0), np.zeros(n)])
    return BoxSet.create(tokens, np.zeros(n), xyz, np.ones((n, 3)), np.zeros(n), names, num_pts=num_pts)


def test_class_range_is_strict_and_uses_the_box_class():
    names = ["car", "car", "pedestrian", "bicycle", "barrier", "traffic_cone"]
    boxes = _at([49.999, 50.0, 39.0, 40.0, 29.0, 30.0], names)
    kept, counts = filter_boxes(boxes, EGO, NUSCENES_CLASS_RANGE_M)
    assert kept.translation[:, 0].tolist() == [149.999, 139.0, 129.0]
    assert (counts.total, counts.after_range) == (6, 3)


def test_points_filter_drops_only_zero():
    boxes = _at([1.0, 2.0, 3.0], ["car"] * 3, num_pts=[0, -1, 7])
    kept, counts = filter_boxes(boxes, EGO, NUSCENES_CLASS_RANGE_M)
    assert kept.num_pts.tolist() == [-1, 7] and counts.after_points == 2


def test_max_range_caps_every_class():
    boxes = _at([10.0, 25.0, 35.0], ["car"] * 3)
    kept, _ = filter_boxes(boxes, EGO, NUSCENES_CLASS_RANGE_M, max_range=30.0)
    assert len(kept) == 2


def test_bike_racks_drop_cycles_inside_only():
    boxes = _at([5.0, 5.0, 5.0, 12.0], ["bicycle", "motorcycle", "car", "bicycle"])
    rack = np.array([[105.0, 200.0, 0.0, 3.0, 2.0, 2.0, 0.4]])
    kept, counts = filter_boxes(boxes, EGO, NUSCENES_CLASS_RANGE_M, bike_racks={"s": rack, "other": rack})
    assert kept.detection_name.tolist() == ["car", "bicycle"]
    assert counts.after_bike_racks == 2


def test_align_samples():
    gt = _at([1.0], ["car"], tokens=("a", "b"))
    with pytest.raises(SampleMismatchError, match=r"1 ground-truth sample\(s\) are missing .*'b'"):
        align_samples(gt, _at([1.0], ["car"], tokens=("a",)), source="p.json")
    with pytest.raises(SampleMismatchError, match=r"not in the ground truth: 'zz'"):
        align_samples(gt, _at([1.0], ["car"], tokens=("a", "b", "zz")))
    kept, _, missing = align_samples(gt, _at([1.0], ["car"], tokens=("a",)), allow_missing=True)
    assert kept.sample_tokens == ("a",) and missing == ["b"] and len(kept) == 1


def test_box_limit_counts_before_filtering():
    boxes = _at(np.full(501, 1e4), ["car"] * 501)  # all out of range, still counted
    with pytest.raises(TooManyBoxesError, match=r"sample 's': 501 predicted boxes, but only <= 500"):
        check_box_limit(boxes, 500, source="p.json")
    check_box_limit(boxes.select(np.arange(500)), 500)
