"""The ORACLE detector: projected ground truth, its error model, and exact boxes on synthetic logs."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from cm3d_pipeline.labeling.detectors import CameraView, box_iou, camera_views
from cm3d_pipeline.labeling.detectors.errors import BackendConfigError
from cm3d_pipeline.labeling.detectors.oracle import OracleDetector, instance_boxes, projected_gt_boxes
from cm3d_pipeline.sensors import SceneLog


def test_exact_oracle_is_the_projected_ground_truth(nusc_views: dict[str, CameraView]) -> None:
    view = nusc_views["CAM_FRONT"]
    dets = OracleDetector().detect([view])[0]
    boxes, classes, tracks = projected_gt_boxes(view, min_lidar_points=1)
    assert len(dets) == len(boxes) > 20
    np.testing.assert_allclose(dets.boxes, boxes)
    assert dets.classes == tuple(classes) and dets.prompts == tuple(f"oracle:{t}" for t in tracks)
    assert (dets.scores == 1.0).all()


def test_error_model_is_seeded_and_does_what_it_says(nusc_views: dict[str, CameraView]) -> None:
    views = list(nusc_views.values())
    exact = OracleDetector().detect(views)
    noisy = OracleDetector(noise=0.1, false_positives_per_image=3.0, seed=5).detect(views)
    again = OracleDetector(noise=0.1, false_positives_per_image=3.0, seed=5).detect(views[::-1])[::-1]
    for a, b in zip(noisy, again):  # per-image seeding: batch order does not matter
        np.testing.assert_allclose(a.boxes, b.boxes)
    fps = sum(d.prompts.count("oracle:false_positive") for d in noisy)
    assert 3 <= fps <= 40
    true = [np.diag(box_iou(e.boxes, n.boxes[:len(e)])) for e, n in zip(exact, noisy) if len(e)]
    ious = np.concatenate(true)
    assert 0.4 < np.median(ious) < 0.99
    assert sum(len(d) for d in OracleDetector(miss_rate=1.0).detect(views)) == 0
    half = sum(len(d) for d in OracleDetector(miss_rate=0.5, seed=1).detect(views))
    assert 0.3 < half / sum(len(d) for d in exact) < 0.7
    with pytest.raises(BackendConfigError, match="miss_rate"):
        OracleDetector(miss_rate=1.5)


def test_synthetic_instance_images_give_tight_visible_boxes(tmp_path: Path) -> None:
    synth = pytest.importorskip("cm3d_pipeline.synth.generate")
    from cm3d_pipeline.synth import SynthConfig

    path = synth.generate_scene(tmp_path / "s.mcap", SynthConfig().with_overrides(num_keyframes=1, image_width=320, image_height=180),
                                seed=3, name="synth-0003")
    with SceneLog(path) as log:
        views = camera_views(log, 0)
    total = 0
    for view in views:
        dets = OracleDetector(min_lidar_points=0).detect([view])[0]
        corners = projected_gt_boxes(dataclasses.replace(view, instance_ids=None), min_lidar_points=0)
        for box, prompt in zip(dets.boxes, dets.prompts):
            k = int(prompt.rsplit(":", 1)[1])
            ys, xs = np.nonzero(view.instance_ids == k)
            assert (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) == tuple(box.astype(int))
            track = prompt.removeprefix("oracle:")
            if track in corners[2]:  # the visible part lies within the whole object's projection
                outer = corners[0][corners[2].index(track)]
                assert (box[:2] >= outer[:2] - 2).all() and (box[2:] <= outer[2:] + 2).all()
        total += len(dets)
    assert total > 10


def test_instance_boxes_in_one_pass_equal_one_pass_per_instance() -> None:
    rng = np.random.default_rng(0)
    ids = np.zeros((180, 320), np.uint16)
    for k in range(1, 40):  # overlapping rectangles, later ones on top, some hidden entirely
        y, x = rng.integers(0, 170), rng.integers(0, 310)
        ids[y:y + rng.integers(1, 30), x:x + rng.integers(1, 30)] = k
    ids[rng.random(ids.shape) < 0.002] = 7  # one instance scattered over the image
    table = instance_boxes(ids)
    assert set(table) == set(np.unique(ids).tolist()) - {0}
    for k, (box, count) in table.items():
        ys, xs = np.nonzero(ids == k)
        assert count == len(xs) and box.tolist() == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
    assert instance_boxes(np.zeros((4, 4), np.uint16)) == {}
