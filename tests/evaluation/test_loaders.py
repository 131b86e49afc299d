"""Validation of the prediction and ground-truth JSON: each error names file, sample, box, field."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from cm3d_pipeline.evaluation.errors import EvaluationInputError
from cm3d_pipeline.evaluation.loaders import (
    load_ground_truth,
    load_predictions,
    parse_ground_truth,
    parse_predictions,
)


def _box(**overrides):
    box = {"translation": [1.0, 2.0, 0.5], "size": [1.8, 4.5, 1.5], "rotation": [1.0, 0.0, 0.0, 0.0],
           "velocity": [0.0, 0.0], "detection_name": "car", "detection_score": 0.5,
           "attribute_name": "vehicle.parked"}
    box.update(overrides)
    return box


def _pred_doc(*boxes):
    return {"results": {"tok-a": [_box()], "tok-b": list(boxes) or [_box()]}, "meta": {}}


def _gt_doc(*boxes):
    doc = _pred_doc(*(boxes or [_box()]))
    for records in doc["results"].values():
        for r in records:
            r.setdefault("num_pts", 4)
    doc["ego_translation"] = {"tok-a": [0.0, 0.0, 0.0], "tok-b": [0.0, 0.0, 0.0]}
    return doc


def test_valid_documents_parse_in_file_order():
    doc = _pred_doc(_box(detection_score=0.1), _box(detection_name="pedestrian", attribute_name=""))
    boxes = parse_predictions(doc).boxes
    assert boxes.sample_tokens == ("tok-a", "tok-b")
    assert boxes.sample_index.tolist() == [0, 1, 1]
    assert boxes.detection_name.tolist() == ["car", "car", "pedestrian"]
    assert boxes.num_pts.tolist() == [-1, -1, -1]
    gt = parse_ground_truth(_gt_doc(_box(velocity=[None, math.nan])))
    assert np.isnan(gt.boxes.velocity[1]).all()  # unknown ground-truth velocity is allowed
    assert gt.ego_positions["tok-b"].tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("box", "field", "message"),
    [
        (_box(size=[1.0, 2.0]), "size", "expected 3 numbers, got 2"),
        (_box(translation=[1.0, math.nan, 0.0]), "translation", "must be finite"),
        (_box(translation=[1.0, "2", 0.0]), "translation", "expected numbers, got str"),
        (_box(rotation=[0.0, 0.0, 0.0, 0.0]), "rotation", "must not be all zeros"),
        (_box(size=[1.0, 0.0, 1.0]), "size", "must be > 0"),
        (_box(velocity=[None, 0.0]), "velocity", "expected numbers, got NoneType"),
        (_box(detection_name="cyclist"), "detection_name", "unknown class str \"cyclist\""),
        (_box(attribute_name="vehicle.flying"), "attribute_name", "unknown attribute"),
        (_box(detection_score=math.nan), "detection_score", "must be a finite number"),
        (_box(detection_score="high"), "detection_score", "must be a finite number"),
        (_box(sample_token="tok-a"), "sample_token", "differs from the sample it is listed under"),
        ({k: v for k, v in _box().items() if k != "velocity"}, "velocity", "required field is missing"),
    ],
)
def test_bad_prediction_box_names_sample_box_and_field(box, field, message):
    with pytest.raises(EvaluationInputError) as info:
        parse_predictions(_pred_doc(_box(), box), source="pred.json")
    text = str(info.value)
    assert text.startswith("file pred.json, sample 'tok-b', box 1, field ") and repr(field) in text
    assert message in text


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ([], "top level must be a JSON object"),
        ({"meta": {}}, "no field 'results'"),
        ({"results": []}, "must map sample tokens to lists of boxes"),
        ({"results": {"t": {}}}, "must be a list of boxes"),
        ({"results": {"t": [3]}}, "each box must be a JSON object"),
        ({"results": {}, "meta": []}, "field 'meta': must be a JSON object"),
    ],
)
def test_bad_document_structure(doc, message):
    with pytest.raises(EvaluationInputError, match=message):
        parse_predictions(doc)


def test_ground_truth_specific_errors():
    doc = _gt_doc()
    del doc["ego_translation"]
    with pytest.raises(EvaluationInputError, match="top-level object"):
        parse_ground_truth(doc)
    doc = _gt_doc()
    del doc["ego_translation"]["tok-b"]
    with pytest.raises(EvaluationInputError, match="sample 'tok-b', field 'ego_translation': no ego position"):
        parse_ground_truth(doc)
    with pytest.raises(EvaluationInputError, match="box 0, field 'num_pts': must be an integer"):
        parse_ground_truth(_gt_doc(_box(num_pts=2.5)))
    with pytest.raises(EvaluationInputError, match="box 0, field 'num_pts': required field is missing"):
        doc = _gt_doc()
        del doc["results"]["tok-b"][0]["num_pts"]
        parse_ground_truth(doc)
    with pytest.raises(EvaluationInputError, match="not the devkit's box-minus-ego vector"):
        parse_ground_truth(_gt_doc(_box(ego_translation=[1.0, 2.0, 0.5])))
    assert parse_ground_truth(_gt_doc(_box(ego_translation=[0.0, 0.0, 0.0]))).boxes.num_pts.tolist() == [4, 4]


def test_files(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"results": {"a": [}')
    with pytest.raises(EvaluationInputError, match=r"file .*bad.json: not valid JSON: .* line 1 column"):
        load_predictions(bad)
    with pytest.raises(EvaluationInputError, match="file not found"):
        load_ground_truth(tmp_path / "missing.json")
    good = tmp_path / "gt.json"
    good.write_text(json.dumps(_gt_doc()))
    assert len(load_ground_truth(good).boxes) == 2


def test_parsing_does_not_modify_the_document():
    doc = _gt_doc(_box(velocity=[None, None]))
    before = copy.deepcopy(doc)
    parse_ground_truth(doc)
    assert doc == before
