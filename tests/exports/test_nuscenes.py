"""The nuScenes export: format edges, every keyframe present, a GT file `cm3d eval` accepts."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from cm3d_pipeline.boxes import boxes_table, empty_boxes
from cm3d_pipeline.evaluation.pseudo_labels import evaluate_box_tables, samples_from_manifest
from cm3d_pipeline.evaluation.runner import evaluate_files
from cm3d_pipeline.exports.errors import ExportError
from cm3d_pipeline.exports.nuscenes import export_nuscenes
from cm3d_pipeline.scenes import build_manifest
from cm3d_pipeline.sensors.reader import SceneLog
from tests.exports._helpers import log_ground_truth, noisy_boxes


def _manifest(path: Path) -> dict:
    with SceneLog(path) as log:
        return build_manifest(log)


def test_size_rotation_and_velocity_conventions(tiny_log: Path, tmp_path: Path) -> None:
    manifest = _manifest(tiny_log)
    boxes = boxes_table({"scene": "tiny-0000", "frame": [1], "timestamp": [manifest["keyframe_timestamps_ns"][1]],
                         "x": [10.0], "y": [-3.0], "z": [0.9], "length": [4.5], "width": [1.8], "height": [1.6],
                         "yaw": [0.3], "class": ["car"], "score": [0.7], "vx": [np.nan], "vy": [np.nan]})
    written = export_nuscenes(boxes, manifest, tmp_path)
    assert written.results_json == tmp_path / "tiny-0000_results.json" and written.gt_json is None
    doc = json.loads(written.results_json.read_text())
    assert list(doc["results"]) == manifest["keyframe_tokens"]  # every keyframe, in order, empty ones too
    assert [len(v) for v in doc["results"].values()] == [0, 1, 0]
    box = doc["results"][manifest["keyframe_tokens"][1]][0]
    assert box["size"] == [1.8, 4.5, 1.6]
    assert box["rotation"] == pytest.approx([math.cos(0.15), 0.0, 0.0, math.sin(0.15)], abs=1e-15)
    assert box["translation"] == [10.0, -3.0, 0.9] and box["velocity"] == [0.0, 0.0]
    assert box["detection_name"] == "car" and box["detection_score"] == 0.7
    assert doc["meta"]["use_camera"] and doc["meta"]["use_lidar"] and doc["meta"]["use_map"]


def test_ground_truth_file_evaluates_with_the_results_file(synth_log: Path, tmp_path: Path) -> None:
    manifest = _manifest(synth_log)
    gt = log_ground_truth(synth_log)
    written = export_nuscenes(gt, manifest, tmp_path, gt=gt)
    assert written.gt_json == tmp_path / "synth-0000_gt.json" and written.num_boxes == gt.num_rows
    gt_doc = json.loads(written.gt_json.read_text())
    assert list(gt_doc["ego_translation"]) == manifest["keyframe_tokens"]
    samples = samples_from_manifest(manifest)
    maps = []
    for pred in (gt, noisy_boxes(gt)):
        files = export_nuscenes(pred, manifest, tmp_path, gt=gt)
        from_files = evaluate_files(files.gt_json, files.results_json)  # what `cm3d eval` runs
        assert from_files.num_samples == 2
        # The same numbers as the pseudo_label_eval asset computes from the tables.
        assert from_files.to_dict() == evaluate_box_tables(pred, gt, samples).to_dict()
        maps.append(from_files.to_dict()["mAP"])
    assert 0.0 < maps[1] < maps[0]  # noise costs AP


def test_no_gt_file_without_annotations_and_empty_scene(tiny_log: Path, tmp_path: Path) -> None:
    manifest = {**_manifest(tiny_log), "has_annotations": False}
    written = export_nuscenes(empty_boxes(), manifest, tmp_path, gt=log_ground_truth(tiny_log))
    assert written.gt_json is None and not (tmp_path / "tiny-0000_gt.json").exists()
    assert json.loads(written.results_json.read_text())["results"] == {t: [] for t in manifest["keyframe_tokens"]}


def test_dataset_scene_name_is_accepted_and_other_scenes_refused(tiny_log: Path, tmp_path: Path) -> None:
    manifest = {**_manifest(tiny_log), "scene": "tiny-copy", "name": "tiny-0000"}  # file stem differs from the name
    gt = log_ground_truth(tiny_log)
    written = export_nuscenes(gt, manifest, tmp_path, gt=gt)
    assert written.results_json.name == "tiny-copy_results.json" and written.gt_json.name == "tiny-copy_gt.json"
    other = gt.set_column(0, "scene", pa.array(["elsewhere"] * gt.num_rows))
    with pytest.raises(ExportError, match=r"pseudo-labels of scene tiny-copy: rows of scenes \['elsewhere'\]"):
        export_nuscenes(other, manifest, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_manifest_without_ego_positions_is_refused(tiny_log: Path, tmp_path: Path) -> None:
    manifest = _manifest(tiny_log)
    manifest["keyframe_ego_translation"] = [None] * manifest["num_keyframes"]
    with pytest.raises(ExportError, match="re-import the log"):
        export_nuscenes(empty_boxes(), manifest, tmp_path)


def test_unknown_classes_are_refused_and_class_agnostic_boxes_go_to_their_own_file(tiny_log: Path, tmp_path: Path) -> None:
    gt = log_ground_truth(tiny_log)
    manifest = _manifest(tiny_log)
    unknown = gt.set_column(gt.schema.get_field_index("class"), "class", pa.array(["tram"] * gt.num_rows))
    with pytest.raises(ExportError, match="row 0 has class 'tram'; nuScenes results hold only the 10"):
        export_nuscenes(unknown, manifest, tmp_path)
    assert list(tmp_path.iterdir()) == []
    names = ["object"] + gt.column("class").to_pylist()[1:]  # one LiDAR-only box among classified ones
    mixed = gt.set_column(gt.schema.get_field_index("class"), "class", pa.array(names))
    per_class = export_nuscenes(mixed, manifest, tmp_path)
    assert (per_class.num_boxes, per_class.num_left_out) == (gt.num_rows - 1, 1)
    agnostic = export_nuscenes(mixed, manifest, tmp_path, class_agnostic=True)
    assert agnostic.results_json.name == "tiny-0000_results_class_agnostic.json" and agnostic.num_left_out == 0
    doc = json.loads(agnostic.results_json.read_text())
    assert [b["detection_name"] for r in doc["results"].values() for b in r] == ["object"] * gt.num_rows
    assert doc["meta"]["class_agnostic"] and not json.loads(per_class.results_json.read_text())["meta"]["class_agnostic"]
