"""The scene_export asset, materialized through Dagster on a synthetic scene."""

from __future__ import annotations

import json
from pathlib import Path

import dagster as dg
import pyarrow as pa
import pytest

from assets.exports import scene_export
from assets.ground_truth import ground_truth_boxes, scene_ground_truth
from assets.partitions import FRAME_BACKFILL, FRAMES, register_scene_partitions, scene_frame_range_tags
from assets.scenes import scene_manifest
from cm3d_pipeline.exports.foxglove import read_pseudo_labels
from cm3d_pipeline.labelstore import LabelStore
from resources import LabelStoreIOManager, LabelStoreRoot, SensorLogStore
from tests.exports._helpers import noisy_boxes

SCENE = "synth-0000"


@dg.asset(name="fused_pseudo_labels", partitions_def=FRAMES, backfill_policy=FRAME_BACKFILL)
def fake_fused_pseudo_labels(ground_truth_boxes: dict) -> dict:
    """Test stand-in for the real fusion stage: ground truth with seeded noise."""
    return {key: noisy_boxes(table, seed=i) for i, (key, table) in enumerate(sorted(ground_truth_boxes.items()))}


FRAME_STAGE = [ground_truth_boxes, fake_fused_pseudo_labels]
ALL = [scene_manifest, *FRAME_STAGE, scene_ground_truth, scene_export]


@pytest.fixture()
def pipeline(synth_log: Path, tmp_path: Path):
    """An instance with the scene's manifest, frames and ground truth materialized, and its resources."""
    with dg.instance_for_test() as instance:
        register_scene_partitions(instance, {SCENE: 2})
        resources = {"sensor_logs": SensorLogStore(log_dir=str(synth_log.parent)),
                     "io_manager": LabelStoreIOManager(label_store=LabelStoreRoot(root=str(tmp_path / "labels")))}
        dg.materialize(ALL, selection=[scene_manifest], instance=instance, resources=resources, partition_key=SCENE)
        dg.materialize(ALL, selection=FRAME_STAGE, instance=instance, resources=resources, tags=scene_frame_range_tags(SCENE, 2))
        dg.materialize(ALL, selection=[scene_ground_truth], instance=instance, resources=resources, partition_key=SCENE)
        yield instance, resources


def _stored_boxes(labels: Path) -> pa.Table:
    return pa.concat_tables([t for _, t in LabelStore(labels).iter_frames("fused_pseudo_labels", SCENE)])


def _export(instance: dg.DagsterInstance, resources: dict, run_config: dict | None = None) -> dg.ExecuteInProcessResult:
    return dg.materialize(ALL, selection=[scene_export], instance=instance, resources=resources, partition_key=SCENE,
                          run_config=run_config)


def test_scene_export_writes_both_formats(pipeline: tuple, tmp_path: Path) -> None:
    instance, resources = pipeline
    out = tmp_path / "exports"
    result = _export(instance, resources, {"ops": {"scene_export": {"config": {"export_dir": str(out)}}}})
    value = result.output_for_node("scene_export")[SCENE]
    fused = _stored_boxes(tmp_path / "labels")
    assert value == {"foxglove": str(out / f"{SCENE}_pseudo_labels.mcap"), "results_json": str(out / f"{SCENE}_results.json"),
                     "agnostic_results_json": str(out / f"{SCENE}_results_class_agnostic.json"),
                     "gt_json": str(out / f"{SCENE}_gt.json"), "boxes": fused.num_rows}
    agnostic = json.loads(Path(value["agnostic_results_json"]).read_text())
    assert agnostic["meta"]["class_agnostic"] and {b["detection_name"] for r in agnostic["results"].values() for b in r} == {"object"}
    assert fused.num_rows > 0
    assert read_pseudo_labels(value["foxglove"]).column("x").to_pylist() == fused.column("x").to_pylist()
    metadata = result.asset_materializations_for_node("scene_export")[0].metadata
    assert metadata["foxglove"] == dg.MetadataValue.path(value["foxglove"]) and metadata["boxes"].value == fused.num_rows
    assert LabelStore(tmp_path / "labels").read("scene_export", SCENE) == value


def test_default_folder_is_under_the_data_root(pipeline: tuple, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    instance, resources = pipeline
    monkeypatch.setenv("CM3D_HOME", str(tmp_path / "home"))
    value = _export(instance, resources).output_for_node("scene_export")[SCENE]
    assert Path(value["results_json"]).parent == tmp_path / "home" / "exports"


def test_scene_export_refuses_an_incomplete_fan_in(pipeline: tuple, tmp_path: Path) -> None:
    instance, resources = pipeline
    (tmp_path / "labels" / "fused_pseudo_labels" / SCENE / "001.parquet").unlink()
    with pytest.raises(Exception, match=r"fused_pseudo_labels is not materialized for frames \['001'\]"):
        _export(instance, resources, {"ops": {"scene_export": {"config": {"export_dir": str(tmp_path / "exports")}}}})
    assert not (tmp_path / "exports").exists()
