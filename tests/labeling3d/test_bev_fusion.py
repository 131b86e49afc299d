"""BEV LiDAR-only boxes (offline components backend and the SAM hook) and late fusion."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.geometry import make_transform, yaw_to_quat
from cm3d_pipeline.labeling.bev import bev_boxes, component_masks, render_bev
from cm3d_pipeline.labeling.config import BevConfig, FusionConfig, LabelingConfigError
from cm3d_pipeline.labeling.fusion import (CalibrationError, ScoreCalibration, fit_calibration, fuse_boxes, lidar_only_labels,
                                           load_calibration, match_bev, save_calibration, true_positive_labels)


def _scene_points(rng: np.random.Generator) -> np.ndarray:
    """Flat ground at z = -1.8 plus a 4.4 x 1.8 x 1.5 'car' centred at (10, 5), yaw 0.4, in LiDAR frame."""
    ground = np.c_[rng.uniform(-30, 30, (40000, 2)), np.full(40000, -1.8), rng.uniform(0, 50, 40000)]
    u = rng.uniform(-0.5, 0.5, (6000, 3)) * [4.4, 1.8, 1.5]
    c, s = np.cos(0.4), np.sin(0.4)
    car = np.c_[10 + c * u[:, 0] - s * u[:, 1], 5 + s * u[:, 0] + c * u[:, 1], -1.8 + 0.75 + u[:, 2], rng.uniform(0, 100, 6000)]
    return np.concatenate([ground, car]).astype(np.float32)


def test_render_paints_ground_black_and_objects_coloured() -> None:
    pts = _scene_points(np.random.default_rng(0))
    bev = render_bev(pts, BevConfig())
    assert bev.rgb.shape == (600, 600, 3) and abs(bev.ground_z_m + 1.8) < 0.02
    assert bev.occupied[int((5 + 30) / 0.1), int((10 + 30) / 0.1)]  # row = y, column = x
    assert not bev.occupied[int((-20 + 30) / 0.1), int((-20 + 30) / 0.1)]
    assert np.all(bev.rgb[~bev.occupied] == 0)


def test_components_backend_finds_the_car_in_the_global_frame() -> None:
    pts = _scene_points(np.random.default_rng(1))
    T = make_transform(yaw_to_quat(0.5), [100.0, 200.0, 1.8])
    result = bev_boxes(pts, T, BevConfig(), scene="s", frame=3)
    assert result.backend == "bev_components" and result.boxes.num_rows == 1
    b = result.boxes.to_pylist()[0]
    c, s = np.cos(0.5), np.sin(0.5)
    assert abs(b["x"] - (100 + c * 10 - s * 5)) < 0.2 and abs(b["y"] - (200 + s * 10 + c * 5)) < 0.2
    assert abs(b["length"] - 4.4) < 0.3 and abs(b["width"] - 1.8) < 0.3 and abs(b["height"] - 1.5) < 0.1
    assert abs(np.sin(b["yaw"] - 0.9)) < 0.05 and b["class"] == "object" and 0 < b["score"] <= 1
    assert abs(b["z"] - (0.75 + 0.0)) < 0.1  # ground at global z 0, box centre 0.75 above


def test_bev_filters_and_empty_input() -> None:
    assert bev_boxes(np.zeros((0, 5), np.float32), np.eye(4), BevConfig()).reason == "no_lidar_points"
    rng = np.random.default_rng(2)
    ground = np.c_[rng.uniform(-30, 30, (5000, 2)), np.zeros(5000), np.ones(5000)]
    pole = np.c_[rng.uniform(-0.1, 0.1, (200, 2)), rng.uniform(0.5, 3, 200), np.ones(200)]  # aspect ~1, area tiny
    result = bev_boxes(np.concatenate([ground, pole]), np.eye(4), BevConfig())
    assert result.boxes.num_rows == 0 and result.reason == "no_rectangle_passed_the_filters"
    with pytest.raises(LabelingConfigError, match="segmenter"):
        bev_boxes(ground, np.eye(4), BevConfig(backend="sam"))


class ComponentSam:
    """A small real point-prompt segmenter: the connected component under the prompt."""

    name = "component-sam"

    def segment_points(self, image_rgb, points_px):
        import cv2
        occ = (image_rgb.sum(-1) > 0).astype(np.uint8)
        _, labels = cv2.connectedComponents(occ, connectivity=8)
        masks = np.stack([labels == labels[int(y), int(x)] for x, y in points_px])
        return masks, np.full(len(points_px), 0.95), np.full(len(points_px), 0.97)


def test_sam_backend_prompts_a_grid_and_dedups_masks() -> None:
    pts = _scene_points(np.random.default_rng(3))
    result = bev_boxes(pts, np.eye(4), BevConfig(backend="sam", grid_size=64), segmenter=ComponentSam())
    assert result.backend == "sam3d" and result.boxes.num_rows == 1 and result.num_masks == 1
    assert result.boxes.column("score").to_pylist() == [0.95]
    low = bev_boxes(pts, np.eye(4), BevConfig(backend="sam", grid_size=64, min_predicted_iou=0.99), segmenter=ComponentSam())
    assert low.boxes.num_rows == 0


def _boxes(classes, x, y, yaw, scores, length=4.5, width=1.8, source="cm3d"):
    n = len(classes)
    return boxes_table({"class": classes, "x": np.array(x, float), "y": np.array(y, float), "z": np.full(n, 0.7),
                        "length": np.full(n, length), "width": np.full(n, width), "height": np.full(n, 1.4),
                        "yaw": np.array(yaw, float), "score": np.array(scores, float), "source": source,
                        "heading_source": "lane"})


def test_fusion_takes_geometry_from_the_more_confident_box() -> None:
    cm3d = _boxes(["car", "pedestrian", "car"], [0, 20, 40], [0, 0, 0], [0.1, 0, 0], [0.3, 0.5, 0.9])
    lidar = _boxes(["object"] * 3, [0.5, 40.2, -30], [0, 0, 0], [0.1 + np.pi, 0.0, 0], [0.8, 0.2, 0.99],
                   length=4.0, width=1.9, source="bev_components")
    out = fuse_boxes(cm3d, lidar, ScoreCalibration(), FusionConfig(keep_unmatched_lidar=False))
    rows = out.boxes.to_pylist()
    assert out.boxes.num_rows == 3 and out.stats["matched"] == 2 and out.stats["geometry_from_lidar"] == 1
    assert rows[0]["x"] == 0.5 and rows[0]["length"] == 4.0 and rows[0]["class"] == "car"
    assert abs(rows[0]["yaw"] - 0.1) < 1e-9 and rows[0]["heading_source"] == "fusion_lidar"  # mod-pi yaw flipped
    assert rows[2]["x"] == 40 and rows[2]["length"] == 4.5  # CM3D more confident: unchanged
    assert rows[1] == cm3d.to_pylist()[1]
    kept = fuse_boxes(cm3d, lidar, ScoreCalibration(), FusionConfig(unmatched_lidar_class="truck"))
    assert kept.boxes.num_rows == 4 and kept.boxes.column("class").to_pylist()[-1] == "truck"
    assert kept.boxes.column("score").to_pylist()[-1] == pytest.approx(0.99 * FusionConfig().proposal_score_scale)
    by_shape = fuse_boxes(cm3d, lidar, ScoreCalibration(), FusionConfig())  # a 4 x 1.9 x 1.4 box: a car
    assert by_shape.boxes.num_rows == 4 and by_shape.boxes.column("class").to_pylist()[-1] == "car"
    assert by_shape.boxes.column("source").to_pylist()[-1] == "lidar_proposal" and by_shape.stats["lidar_kept"] == 1
    off = fuse_boxes(cm3d, lidar, ScoreCalibration(), FusionConfig(enabled=False))
    assert off.boxes.equals(cm3d)
    assert fuse_boxes(empty_boxes(), lidar, ScoreCalibration(), FusionConfig(keep_unmatched_lidar=False)).boxes.num_rows == 0
    assert fuse_boxes(cm3d, empty_boxes(), ScoreCalibration(), FusionConfig()).boxes.num_rows == 3


def test_calibration_scales_scores_and_decides_the_winner() -> None:
    cm3d = _boxes(["car"], [0], [0], [0], [0.6])
    lidar = _boxes(["object"], [0.3], [0], [0], [0.7], length=4.0)
    assert fuse_boxes(cm3d, lidar, ScoreCalibration(), FusionConfig()).stats["geometry_from_lidar"] == 1
    damped = ScoreCalibration("linear", 0.5)
    np.testing.assert_allclose(damped.apply(np.array([0.7])), [0.35])
    assert fuse_boxes(cm3d, lidar, damped, FusionConfig()).stats["geometry_from_lidar"] == 0


def test_a_frame_without_images_gets_its_lidar_only_boxes_with_calibrated_scores() -> None:
    lidar = boxes_table({"scene": "s", "frame": 0, "timestamp": 0, "class": "object", "score": np.array([0.3, 0.8]),
                         "x": np.array([5.0, 9.0]), "y": 0.0, "z": 0.8, "length": 4.0, "width": 1.8, "height": 1.5, "yaw": 0.3})
    result = lidar_only_labels(lidar, ScoreCalibration("linear", 0.5))
    assert result.boxes.column("class").to_pylist() == ["object", "object"]
    np.testing.assert_allclose(result.boxes.column("score").to_numpy(), [0.15, 0.4])
    np.testing.assert_allclose(result.boxes.column("x").to_numpy(), [5.0, 9.0])
    assert result.stats == {"lidar": 2, "lidar_only_frames": 1, "lidar_only_boxes": 2}
    assert lidar_only_labels(empty_boxes(), ScoreCalibration()).boxes.num_rows == 0


def test_calibration_fit_and_versioned_artifact(tmp_path) -> None:
    rng = np.random.default_rng(0)
    scores = rng.uniform(0.5, 1.0, 2000)  # over-confident: true precision is half the score
    labels = rng.uniform(size=2000) < scores / 2
    lin = fit_calibration(scores, labels, method="linear", fitted_on=("heldout-a",))
    assert np.mean(lin.apply(scores)) == pytest.approx(np.mean(labels), abs=0.05)
    assert lin.parameter == pytest.approx(0.52, abs=0.08) and lin.fitted_on == ("heldout-a",)
    cal = fit_calibration(scores, labels, method="temperature")
    assert cal.parameter > 1  # over-confident scores above 0.5 are pulled toward 0.5
    identity = ScoreCalibration().apply(scores)
    bce = lambda c: -np.mean(labels * np.log(c) + (1 - labels) * np.log(1 - c))  # noqa: E731
    assert bce(cal.apply(scores)) < bce(identity)
    path = save_calibration(cal, tmp_path / "cal.json")
    assert load_calibration(path) == cal
    path.write_text(path.read_text().replace('"version": 1', '"version": 99'))
    with pytest.raises(CalibrationError, match="version"):
        load_calibration(path)
    with pytest.raises(CalibrationError):
        fit_calibration(np.zeros(0), np.zeros(0))


def test_true_positive_labels_and_matching() -> None:
    gt = _boxes(["car", "car"], [0, 10], [0, 0], [0, 0], [1, 1])
    pred = _boxes(["object"] * 3, [0.5, 0.9, 16], [0, 0, 0], [0, 0, 0], [0.9, 0.95, 0.5])
    assert true_positive_labels(pred, gt).tolist() == [False, True, False]
    pairs, iou = match_bev(pred, gt, 0.2)
    assert pairs.tolist() == [[1, 0]] or pairs.tolist() == [[0, 0]]
    assert match_bev(empty_boxes(), gt, 0.2)[0].shape == (0, 2)
