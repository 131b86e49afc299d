"""Box IoU, NMS, class-wise NMS across synonyms, threshold, resize mapping, the prompt table."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from cm3d_pipeline.classes import CLASSES
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.labeling.detectors import CameraView, Detections, box_iou, classwise_nms, nms
from cm3d_pipeline.labeling.detectors.base import ImageDetector, scale_intrinsics
from cm3d_pipeline.labeling.detectors.prompts import load_prompt_table
from tests.tiny_logs import tiny_camera


def test_box_iou_known_values() -> None:
    a = np.array([[0, 0, 10, 10], [0, 0, 0, 0]])
    b = np.array([[5, 0, 15, 10], [0, 0, 10, 10], [20, 20, 30, 30]])
    iou = box_iou(a, b)
    np.testing.assert_allclose(iou[0], [50 / 150, 1.0, 0.0])
    np.testing.assert_allclose(iou[1], [0, 0, 0])
    assert box_iou(np.zeros((0, 4)), b).shape == (0, 3)


def test_nms_keeps_best_and_separate_boxes() -> None:
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 9.5], [50, 50, 60, 60]], float)
    assert nms(boxes, np.array([0.5, 0.9, 0.3]), 0.75).tolist() == [1, 2]
    assert nms(boxes, np.array([0.5, 0.9, 0.3]), 0.99).tolist() == [1, 0, 2]
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


def test_classwise_nms_only_within_a_class() -> None:
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [0, 0, 10, 10]], float)
    keep = classwise_nms(boxes, np.array([0.4, 0.8, 0.6]), ["car", "car", "truck"], 0.75)
    assert keep.tolist() == [1, 2]


class _FixedDetector(ImageDetector):
    """Returns fixed raw detections in the resized frame: synonyms on one object, a weak box."""

    name = "fixed"

    def _detect_images(self, images: list[NDArray]) -> list[Detections]:
        boxes = np.array([[100, 100, 200, 200], [102, 101, 201, 199], [300, 300, 340, 380], [10, 10, 20, 20]], float)
        return [Detections(boxes, ("car", "car", "pedestrian", "bus"), np.array([0.31, 0.47, 0.2, 0.05]),
                           ("sedan", "car", "person", "bus")) for _ in images]


def _view(width: int = 1600, height: int = 900) -> CameraView:
    return CameraView("s", 0, "CAM_FRONT", np.zeros((height, width, 3), np.uint8), tiny_camera(), np.eye(4))


def test_synonyms_collapse_threshold_and_boxes_return_in_stored_pixels() -> None:
    det = _FixedDetector(score_threshold=0.10, nms_iou=0.75, resize=(1024, 576))
    out = det.detect([_view(), _view()])
    assert len(out) == 2
    d = out[0]
    assert d.classes == ("car", "pedestrian")  # "sedan" box suppressed by the "car" box; bus below 0.10
    assert d.prompts == ("car", "person")
    np.testing.assert_allclose(d.scores, [0.47, 0.2])  # raw float scores, not rounded
    np.testing.assert_allclose(d.boxes[0], np.array([102, 101, 201, 199]) / 0.64)


def test_scale_intrinsics_keeps_k22() -> None:
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    Ks = scale_intrinsics(K, 0.64, 0.64)
    np.testing.assert_allclose(Ks[:2], K[:2] * 0.64)
    assert Ks[2].tolist() == [0, 0, 1]


def test_prompt_table_matches_method() -> None:
    table = load_prompt_table()
    assert set(table.classes) == set(CLASSES)
    assert table.class_of["sedan car"] == "car" and table.class_of["lorry"] == "truck"
    assert table.class_of["person"] == "pedestrian" and table.class_of["truck trailer"] == "trailer"
    text = table.grounding_dino_text()
    assert text.startswith("bicycle . cycle . sedan car . car") and text.endswith("truck trailer .")


def test_prompt_table_errors_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "syn.json"
    bad.write_text(json.dumps({"car": ["car"], "spaceship": ["ufo"]}))
    with pytest.raises(Cm3dError, match="unknown class 'spaceship'"):
        load_prompt_table(bad)
    bad.write_text(json.dumps({"car": ["car"], "truck": ["car"]}))
    with pytest.raises(Cm3dError, match="repeated"):
        load_prompt_table(bad)
    with pytest.raises(Cm3dError, match="does not exist"):
        load_prompt_table(tmp_path / "nope.json")


def test_resize_shrinks_to_fit_and_never_enlarges() -> None:
    from cm3d_pipeline.labeling.detectors.base import resize_for_detection

    image, sx, sy = resize_for_detection(np.zeros((900, 1600, 3), np.uint8), (1024, 576))
    assert image.shape[:2] == (576, 1024) and sx == sy == 0.64
    small = np.zeros((180, 320, 3), np.uint8)
    assert resize_for_detection(small, (1024, 576))[0] is small
    assert resize_for_detection(np.zeros((900, 1600, 3), np.uint8), None)[1:] == (1.0, 1.0)


def test_class_name_prompts_have_one_phrase_per_class() -> None:
    from cm3d_pipeline.classes import CLASSES
    from cm3d_pipeline.labeling.detectors.prompts import class_name_prompts

    table = class_name_prompts()
    assert len(table.phrases) == len(CLASSES) and table.class_of["traffic cone"] == "traffic_cone"
    assert table.grounding_dino_text().startswith("car . truck")
