"""coco-ssd on the real nuScenes CAM_FRONT, against ground-truth boxes projected into the image."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cm3d_pipeline.labeling.detectors import CameraView, ModelWeightsError, box_iou
from cm3d_pipeline.labeling.detectors.coco_ssd import CocoSsdDetector, coco_class_map, locate_model_dir, tile_windows
from tests.labeling2d._real import visible_gt


@pytest.fixture(scope="module")
def coco() -> CocoSsdDetector:
    return CocoSsdDetector(resize=(1024, 576))


def test_finds_the_visible_cars_pedestrians_and_truck(coco: CocoSsdDetector, nusc_views: dict[str, CameraView]) -> None:
    view = nusc_views["CAM_FRONT"]
    dets = coco.detect([view])[0]
    gt, classes, _ = visible_gt(view, ("car", "pedestrian", "truck"))
    # 2026-12: visible (>= 5 LiDAR points, not cut by the border) in CAM_FRONT: truck 0.72,
    # car 0.67, car 0.77, pedestrian 0.69, distant truck (7 points) 0.41.
    assert sorted(classes) == ["car", "car", "pedestrian", "truck", "truck"]
    for box, cls in zip(gt, classes):
        same = [i for i, c in enumerate(dets.classes) if c == cls]
        best = box_iou(box[None], dets.boxes[same]).max() if same else 0.0
        assert best >= (0.35 if (box[2] - box[0]) < 80 and cls == "truck" else 0.5), (cls, box, best)
    assert dets.scores.min() >= 0.10 and np.all(np.diff(dets.scores) <= 0)
    assert set(dets.classes) <= {"car", "truck", "bus", "pedestrian", "bicycle", "motorcycle"}
    assert dets.boxes[:, 2].max() <= view.size[0] and dets.boxes[:, 3].max() <= view.size[1]


def test_class_map_and_blind_classes(coco: CocoSsdDetector) -> None:
    m = coco_class_map()
    assert {k: v[1] for k, v in m.items()} == {1: "pedestrian", 2: "bicycle", 3: "car", 4: "motorcycle", 6: "bus", 8: "truck"}
    assert coco.blind_classes == ("trailer", "construction_vehicle", "traffic_cone", "barrier")


def test_tiles_cover_the_image() -> None:
    wins = tile_windows(1600, 900, (2, 1), 0.2)
    assert len(wins) == 2 and wins[0][0] == 0 and wins[1][0] + wins[1][2] == 1600 and wins[0][2] > 800


def test_missing_or_incomplete_weights_name_the_files(tmp_path: Path) -> None:
    with pytest.raises(ModelWeightsError, match=r"lacks frozen_inference_graph.pb, ssd_mobilenet"):
        CocoSsdDetector(tmp_path)
    (tmp_path / "frozen_inference_graph.pb").write_bytes(b"")
    with pytest.raises(ModelWeightsError, match=r"lacks ssd_mobilenet_v2_coco_2018_03_29.pbtxt"):
        CocoSsdDetector(tmp_path)
    assert (locate_model_dir() / "frozen_inference_graph.pb").is_file()
