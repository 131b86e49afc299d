"""The 3D labeling assets materialize on a synthetic scene with exact masks standing in for the 2D stage."""


import shutil
from pathlib import Path

import dagster as dg
import pyarrow as pa
import pytest

from assets._frames import frames_by_scene
from assets.lifting import LIFTING_ASSETS
from assets.partitions import FRAME_BACKFILL, FRAMES, SCENE_OF_FRAME, register_scene_partitions, scene_frame_range_tags
from assets.scenes import scene_manifest
from cm3d_pipeline.labelstore import LabelStore
from resources import LabelStoreIOManager, LabelStoreRoot, SensorLogStore
from resources.labeling import LabelingSettings
from resources.models import Segmenter
from tests.labeling3d._helpers import exact_masks


@dg.asset(partitions_def=FRAMES, ins={"scene_manifest": dg.AssetIn(partition_mapping=SCENE_OF_FRAME)},
          backfill_policy=FRAME_BACKFILL)
def camera_masks(context: dg.AssetExecutionContext, sensor_logs: SensorLogStore, scene_manifest: dict) -> dict[str, pa.Table]:
    """Test stand-in for the 2D stage: exact masks from the synthetic instance images."""
    out = {}
    for scene, frames in frames_by_scene(context, scene_manifest).items():
        with sensor_logs.open(scene) as log:
            for key, index in frames:
                out[key] = exact_masks(log, log.keyframe(index))
    return out


def _run(logs: Path, labels: Path, instance: dg.DagsterInstance, overrides: dict) -> dg.ExecuteInProcessResult:
    resources = {"sensor_logs": SensorLogStore(log_dir=str(logs)), "io_manager": LabelStoreIOManager(label_store=LabelStoreRoot(root=str(labels))),
                 "label_store": LabelStoreRoot(root=str(labels)), "labeling": LabelingSettings.from_overrides(overrides),
                 "segmenter": Segmenter(backend="box")}  # bev_boxes takes it for bev.backend "sam" only
    register_scene_partitions(instance, {"synth-3d": 2})
    dg.materialize([scene_manifest], instance=instance, resources=resources, partition_key="synth-3d")
    result = dg.materialize([scene_manifest, camera_masks, *LIFTING_ASSETS], selection=[camera_masks, *LIFTING_ASSETS],
                            instance=instance, resources=resources, tags=scene_frame_range_tags("synth-3d", 2))
    stored = {(e.asset_key.path[-1], e.partition) for e in result.get_asset_materialization_events()}
    assert stored == {(a.key.path[-1], f"{f}|synth-3d") for a in [camera_masks, *LIFTING_ASSETS] for f in ("000", "001")}
    return result


def test_lifting_assets_materialize_with_metadata(synth_log: Path, tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(synth_log, logs / "synth-3d.mcap")
    with dg.instance_for_test() as instance:
        result = _run(logs, tmp_path / "labels", instance, {})
        meta = {m.asset_key.to_user_string(): m.metadata for m in result.asset_materializations_for_node("frame_cuboids")}
        cub = meta["frame_cuboids"]
        assert cub["boxes"].value > 10 and "lane" in cub["heading_sources"].data
        store = LabelStore(tmp_path / "labels")
        sweeps = store.read("lidar_sweeps", "synth-3d", "001")
        assert sweeps.shape[1] == 5 and sweeps.shape[0] > 50000
        fused = store.read("fused_pseudo_labels", "synth-3d", "000")
        nms = store.read("nms_cuboids", "synth-3d", "000")
        frame = store.read("frame_cuboids", "synth-3d", "000")
        assert 0 < nms.num_rows <= frame.num_rows and fused.num_rows == nms.num_rows
        bev_meta = result.asset_materializations_for_node("bev_boxes")[0].metadata
        assert bev_meta["backend"].value == "bev_components"
        # Ablation by configuration alone: NMS off passes every frame cuboid through.
        _run(logs, tmp_path / "labels_off", instance, {"nms.enabled": False, "fusion.enabled": False})
        store_off = LabelStore(tmp_path / "labels_off")
        assert store_off.read("nms_cuboids", "synth-3d", "000").num_rows == store_off.read("frame_cuboids", "synth-3d", "000").num_rows


@pytest.mark.slow
def test_fusion_calibration_is_fitted_on_held_out_scenes_and_used_by_fusion(tmp_path: Path) -> None:
    from cm3d_pipeline.orchestration import definitions as d
    from cm3d_pipeline.labeling.fusion import load_calibration
    from cm3d_pipeline.orchestration.local_runs import run_scenes
    from cm3d_pipeline.synth import SynthConfig, generate_scene
    from resources.models import Detector2D, Segmenter

    logs, labels = tmp_path / "logs", tmp_path / "labels"
    for i in range(2):
        generate_scene(logs / f"synth-000{i}.mcap", SynthConfig().with_overrides(num_keyframes=2, image_width=480, image_height=270),
                       seed=i, name=f"synth-000{i}")
    models = {"detector": Detector2D(backend="oracle"), "segmenter": Segmenter(backend="box")}
    with dg.instance_for_test() as instance:
        run_scenes(instance, logs, labels, resources=models, log_level="WARNING")
        config = {"ops": {"fusion_calibration": {"config": {"held_out_scenes": ["synth-0000"]}}}}
        result = dg.materialize(d.ALL_ASSETS, selection=d.CALIBRATION_ASSETS, instance=instance, run_config=config,
                                resources=d.build_resources(log_dir=str(logs), label_root=str(labels), **models))
        assert [e.asset_key.path[-1] for e in result.get_asset_materialization_events()] == ["fusion_calibration"]
        artifact = labels / "fusion_calibration" / "all.json"
        calibration = load_calibration(artifact)
        assert calibration.fitted_on == ("synth-0000",) and calibration.num_samples > 0 and calibration.parameter != 1.0
        # fused_pseudo_labels depends on the calibration: re-labelling the other scene uses it ...
        run_scenes(instance, logs, labels, scenes=["synth-0001"], resources=models, log_level="WARNING")
        event = instance.get_latest_materialization_event(dg.AssetKey("fused_pseudo_labels"))
        used = event.asset_materialization.metadata["calibration"].value
        assert used["fitted_on"] == ["synth-0000"] and used["parameter"] == calibration.parameter
        # ... unless switched off
        run_scenes(instance, logs, labels, scenes=["synth-0001"], resources=models, log_level="WARNING",
                   labeling_overrides={"fusion.use_calibration": False})
        event = instance.get_latest_materialization_event(dg.AssetKey("fused_pseudo_labels"))
        assert event.asset_materialization.metadata["calibration"].value["parameter"] == 1.0
