"""camera_detections and camera_masks materialize through Dagster on the real nuScenes keyframe."""

from __future__ import annotations

from pathlib import Path

import dagster as dg
import numpy as np
import pytest

from assets.detection import camera_detections, camera_masks
from assets.partitions import register_scene_partitions, scene_frame_range_tags
from assets.scenes import scene_manifest
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.labeling.detectors.base import Detections, DetectorBackend
from cm3d_pipeline.labeling.detectors.prompts import class_name_prompts, load_prompt_table
from resources import LabelStoreIOManager, LabelStoreRoot, SensorLogStore, models
from resources.labeling import LabelingSettings
from resources.models import Detector2D, Segmenter

SCENE = "scene-0061"


@pytest.fixture(scope="module")
def nusc_logs(nusc_log: Path) -> Path:
    """The log directory holding the real keyframe as scene-0061."""
    return nusc_log.parent


def _materialize(logs: Path, labels: Path, detector: Detector2D, segmenter: Segmenter) -> dg.ExecuteInProcessResult:
    with dg.instance_for_test() as instance:
        register_scene_partitions(instance, {SCENE: 1})
        resources = {"sensor_logs": SensorLogStore(log_dir=str(logs)), "io_manager": LabelStoreIOManager(label_store=LabelStoreRoot(root=str(labels))),
                     "label_store": LabelStoreRoot(root=str(labels)), "detector": detector, "segmenter": segmenter,
                     "labeling": LabelingSettings()}
        dg.materialize([scene_manifest], instance=instance, resources=resources, partition_key=SCENE)
        result = dg.materialize([scene_manifest, camera_detections, camera_masks], selection=[camera_detections, camera_masks],
                                instance=instance, resources=resources, tags=scene_frame_range_tags(SCENE, 1))
        stored = {(e.asset_key.path[-1], e.partition) for e in result.get_asset_materialization_events()}
        assert stored == {("camera_detections", f"000|{SCENE}"), ("camera_masks", f"000|{SCENE}")}
        return result


def test_offline_defaults_materialize_both_assets(nusc_logs: Path, tmp_path: Path) -> None:
    # score_threshold 0.3 instead of 0.10 only to keep GrabCut's time small in the test.
    result = _materialize(nusc_logs, tmp_path / "labels", Detector2D(score_threshold=0.3), Segmenter())
    store = LabelStore(tmp_path / "labels")
    dets = store.read("camera_detections", SCENE, "000")
    masks = store.read("camera_masks", SCENE, "000")
    assert dets.num_rows >= 8 and set(dets.column("source").to_pylist()) == {"coco-ssd+yolov4-tiny"}
    assert masks.num_rows == dets.num_rows and masks.column("x1").to_pylist() == dets.column("x1").to_pylist()
    assert min(masks.column("mask_area").to_pylist()) >= 0 and sum(masks.column("mask_area").to_pylist()) > 10_000
    mats = {m.asset_key.to_user_string(): m for m in (e.event_specific_data.materialization
                                                     for e in result.get_asset_materialization_events())}
    det_meta, mask_meta = mats["camera_detections"].metadata, mats["camera_masks"].metadata
    assert det_meta["boxes"].value == dets.num_rows
    assert "traffic_cone" in det_meta["classes_not_detectable"].value and not det_meta["oracle"].value
    assert det_meta["boxes_per_camera"].value.get("CAM_FRONT", 0) >= 4
    # the first frame of a scene embeds a small overlay; every frame's full-size PNG is a file in the label store
    assert "data:image/png;base64," in mask_meta["overlay"].value and "CAM_FRONT" in mask_meta["overlay"].value
    assert len(mask_meta["overlay"].value) < 120_000
    overlay = Path(mask_meta["overlay_path"].value)
    assert overlay.is_file() and overlay.read_bytes()[:4] == b"\x89PNG" and overlay.is_relative_to(tmp_path / "labels")
    assert mask_meta["detector"].value == "coco-ssd+yolov4-tiny"


def test_oracle_box_segmenter_is_marked(nusc_logs: Path, tmp_path: Path) -> None:
    result = _materialize(nusc_logs, tmp_path / "labels", Detector2D(backend="oracle"), Segmenter(backend="box"))
    dets = LabelStore(tmp_path / "labels").read("camera_detections", SCENE, "000")
    assert dets.num_rows > 20 and set(dets.column("source").to_pylist()) == {"oracle"}
    meta = next(e.event_specific_data.materialization.metadata for e in result.get_asset_materialization_events()
                if e.asset_key.to_user_string() == "camera_detections")
    assert meta["oracle"].value and "ORACLE" in meta["oracle_note"].value


def test_oracle_on_a_synthetic_scene_covers_every_frame_and_camera(tmp_path: Path) -> None:
    synth = pytest.importorskip("cm3d_pipeline.synth.generate")
    from cm3d_pipeline.synth import SynthConfig

    logs, labels = tmp_path / "logs", tmp_path / "labels"
    synth.generate_scene(logs / "synth-0001.mcap", SynthConfig().with_overrides(num_keyframes=2, image_width=320, image_height=180),
                         seed=1, name="synth-0001")
    with dg.instance_for_test() as instance:
        register_scene_partitions(instance, {"synth-0001": 2})
        resources = {"sensor_logs": SensorLogStore(log_dir=str(logs)), "io_manager": LabelStoreIOManager(label_store=LabelStoreRoot(root=str(labels))),
                     "label_store": LabelStoreRoot(root=str(labels)),
                     "detector": Detector2D(backend="oracle", oracle_noise=0.05, oracle_seed=1),
                     "segmenter": Segmenter(grabcut_crop_px=64), "labeling": LabelingSettings()}
        dg.materialize([scene_manifest], instance=instance, resources=resources, partition_key="synth-0001")
        result = dg.materialize([scene_manifest, camera_detections, camera_masks], selection=[camera_detections, camera_masks],
                                instance=instance, resources=resources, tags=scene_frame_range_tags("synth-0001", 2))
        per_partition = {(e.asset_key.to_user_string(), e.partition): e.event_specific_data.materialization.metadata
                         for e in result.get_asset_materialization_events()}
    assert set(per_partition) == {(a, f"{f}|synth-0001") for a in ("camera_detections", "camera_masks") for f in ("000", "001")}
    store = LabelStore(labels)
    for frame in ("000", "001"):
        dets, masks = store.read("camera_detections", "synth-0001", frame), store.read("camera_masks", "synth-0001", frame)
        assert dets.num_rows > 5 and set(dets.column("frame").to_pylist()) == {int(frame)}
        assert masks.num_rows == dets.num_rows and set(masks.column("source").to_pylist()) == {"oracle"}
        meta = per_partition[("camera_detections", f"{frame}|synth-0001")]
        assert meta["boxes"].value == dets.num_rows and meta["oracle"].value
        assert Path(meta["overlay_path"].value).is_file() and (("overlay" in meta) == (frame == "000"))
        assert per_partition[("camera_masks", f"{frame}|synth-0001")]["oracle"].value


class _PromptRecorder(DetectorBackend):
    """A prompted backend that finds nothing and remembers the prompt table it was built with."""

    name = "recorder"

    def __init__(self, prompts: object) -> None:
        self.prompts = prompts

    def detect(self, views: list) -> list[Detections]:
        return [Detections(np.zeros((0, 4)), (), np.zeros(0)) for _ in views]


def test_the_labeling_setting_synonym_prompts_decides_the_prompts_a_prompted_detector_gets(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """One owner: `cm3d label --set '{"synonym_prompts": false}'` (the labeling resource) reaches the detector."""
    from cm3d_pipeline.synth import SynthConfig
    from cm3d_pipeline.synth.generate import generate_scene

    built: list = []
    monkeypatch.setitem(models.DETECTOR_BUILDERS, "owlv2", lambda r, prompts: built.append(prompts) or _PromptRecorder(prompts))
    logs = tmp_path / "logs"
    generate_scene(logs / "synth-0001.mcap", SynthConfig().with_overrides(num_keyframes=1, image_width=160, image_height=90),
                   seed=1, name="synth-0001")
    for synonyms in (True, False):
        labels = tmp_path / f"labels-{synonyms}"
        with dg.instance_for_test() as instance:
            register_scene_partitions(instance, {"synth-0001": 1})
            root = LabelStoreRoot(root=str(labels))
            resources = {"sensor_logs": SensorLogStore(log_dir=str(logs)), "io_manager": LabelStoreIOManager(label_store=root),
                         "label_store": root, "detector": Detector2D(backend="owlv2", weights="unused"),
                         "labeling": LabelingSettings.from_overrides({"synonym_prompts": synonyms})}
            dg.materialize([scene_manifest], instance=instance, resources=resources, partition_key="synth-0001")
            dg.materialize([scene_manifest, camera_detections], selection=[camera_detections], instance=instance,
                           resources=resources, tags=scene_frame_range_tags("synth-0001", 1))
        stored = LabelStore(labels).read("camera_detections", "synth-0001", "000")
        assert stored.num_rows == 0 and "score" in stored.column_names  # the recorder finds nothing; its table is stored
    assert [len(p.phrases) for p in built] == [len(load_prompt_table().phrases), len(class_name_prompts().phrases)]
    assert built[0].phrases != built[1].phrases
