"""Evaluating BOX_SCHEMA tables, as the pseudo-label evaluation asset does."""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow as pa

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.evaluation.pseudo_labels import evaluate_box_tables, pr_curve_png, samples_from_manifest

MANIFEST = {"scene": "s", "keyframe_tokens": ["t0", "t1"], "keyframe_timestamps_ns": [0, 500],
            "keyframe_ego_translation": [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]}


def _gt() -> pa.Table:
    return boxes_table({
        "scene": "s", "frame": [0, 0, 1], "x": [10.0, 0.0, 12.0], "y": [0.0, 8.0, 0.5], "z": [0.8, 0.9, 0.8],
        "length": [4.5, 0.7, 4.5], "width": [1.9, 0.6, 1.9], "height": [1.6, 1.7, 1.6], "yaw": [0.1, 0.0, 0.1],
        "class": ["car", "pedestrian", "car"], "num_points": [50, 10, 40], "vx": [np.nan, 0.0, 1.0],
        "attribute": ["vehicle.moving", "pedestrian.standing", "vehicle.moving"],
    })


def test_perfect_table_scores_one_and_a_miss_halves_recall() -> None:
    samples = samples_from_manifest(MANIFEST)
    report = evaluate_box_tables(_gt(), _gt(), samples)
    assert np.isclose(report.metrics.label_aps["car"][2.0], 1.0) and np.isclose(report.metrics.label_aps["pedestrian"][0.5], 1.0)
    missing_one_car = _gt().slice(0, 2)
    aps = evaluate_box_tables(missing_one_car, _gt(), samples).metrics.label_aps["car"]
    assert 0.0 < aps[2.0] < 1.0
    assert evaluate_box_tables(empty_boxes(), _gt(), samples).metrics.mean_ap == 0.0


def test_pr_curve_png_decodes() -> None:
    report = evaluate_box_tables(_gt(), _gt(), samples_from_manifest(MANIFEST))
    img = cv2.imdecode(np.frombuffer(pr_curve_png(report), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (360, 520, 3) and (img < 250).any()
