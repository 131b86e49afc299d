"""relabel_schedule requests exactly the scenes whose stored labels are stale, and nothing after they re-run."""

from __future__ import annotations


import dagster as dg
import pytest

from assets.lifting import nms_cuboids
from assets.partitions import frame_partition_key, scene_frame_range_tags
from assets.schedules import build_relabel_schedule
from cm3d_pipeline.orchestration import definitions as d
from cm3d_pipeline.orchestration.local_runs import run_scenes
from cm3d_pipeline.synth import SynthConfig, generate_scene
from resources.labeling import LabelingSettings
from resources.models import Detector2D, Segmenter

pytestmark = pytest.mark.slow  # whole DAG runs or subprocesses (pyproject: markers)

SCENES = ("synth-0000", "synth-0001")
MODELS = {"detector": Detector2D(backend="oracle"), "segmenter": Segmenter(backend="box")}


@pytest.fixture(scope="module")
def labelled(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Two labelled 2-keyframe scenes on one instance (kept for the module; tests copy nothing and write no labels)."""
    root = tmp_path_factory.mktemp("relabel")
    logs, labels = root / "logs", root / "labels"
    config = SynthConfig().with_overrides(num_keyframes=2, image_width=320, image_height=180)
    for i, scene in enumerate(SCENES):
        generate_scene(logs / f"{scene}.mcap", config, seed=i, name=scene)
    (root / "dagster").mkdir()
    (root / "dagster" / "dagster.yaml").touch()
    instance = dg.DagsterInstance.from_config(str(root / "dagster"))
    run_scenes(instance, logs, labels, resources=MODELS, log_level="WARNING")
    return {"root": root, "logs": logs, "labels": labels, "instance": instance}


def _resources(world: dict, **extra: object) -> dict:
    return {**d.build_resources(log_dir=str(world["logs"]), label_root=str(world["labels"]), **MODELS), **extra}


def _tick(world: dict, frame_assets: list, resources: dict) -> list[dg.RunRequest]:
    schedule = build_relabel_schedule(d.frames_job, frame_assets, resources)
    result = schedule.evaluate_tick(dg.build_schedule_context(instance=world["instance"]))
    return list(result.run_requests or [])


def _run(world: dict, assets: list, resources: dict, request: dg.RunRequest) -> None:
    """Run what a tick requested, as the daemon would; it must store exactly the selection over the scene's frames."""
    result = dg.materialize(assets, selection=request.asset_selection, instance=world["instance"], resources=resources,
                            tags=request.tags)
    scene = request.tags["cm3d/relabel"]
    stored = {(e.asset_key.path[-1], e.partition) for e in result.get_asset_materialization_events()}
    assert stored == {(k.path[-1], str(frame_partition_key(scene, i))) for k in request.asset_selection for i in range(2)}


def _scenes(requests: list[dg.RunRequest]) -> dict[str, list[str]]:
    return {r.tags["cm3d/relabel"]: sorted(k.path[-1] for k in r.asset_selection) for r in requests}


def test_nothing_is_requested_when_every_label_is_current(labelled: dict) -> None:
    assert _tick(labelled, d.FRAME_ASSETS, _resources(labelled)) == []


def test_a_code_version_bump_requests_exactly_the_scenes_still_labelled_with_the_old_code(labelled: dict) -> None:
    """Bump nms_cuboids; re-run one scene under the new code; the tick asks for the other one only."""
    bumped = nms_cuboids.map_asset_specs(lambda spec: spec.replace_attributes(code_version="2-test"))
    assets = [bumped if a.key == nms_cuboids.key else a for a in d.FRAME_ASSETS]
    resources = _resources(labelled)
    everything = [a for a in d.LABELING_ASSETS if a.key != nms_cuboids.key] + [bumped]
    requests = _tick(labelled, assets, resources)
    assert _scenes(requests) == {s: ["fused_pseudo_labels", "nms_cuboids"] for s in SCENES}
    # run what the tick asked for scene 1, as the daemon would; then only scene 0 remains
    request = next(r for r in requests if r.tags["cm3d/relabel"] == "synth-0001")
    _run(labelled, everything, resources, request)
    requests = _tick(labelled, assets, resources)
    assert _scenes(requests) == {"synth-0000": ["fused_pseudo_labels", "nms_cuboids"]}
    assert requests[0].tags["dagster/asset_partition_range_end"] == str(frame_partition_key("synth-0000", 1))
    _run(labelled, everything, resources, requests[0])
    assert _tick(labelled, assets, resources) == []
    # back on the code location's code version: both scenes are stale again (their nms is "2-test")
    assert set(_scenes(_tick(labelled, d.FRAME_ASSETS, resources))) == set(SCENES)
    for scene in SCENES:  # restore for the other tests
        dg.materialize(d.LABELING_ASSETS, selection=[nms_cuboids, *d.FRAME_ASSETS[-1:]], instance=labelled["instance"],
                       resources=resources, tags=scene_frame_range_tags(scene, 2))
    assert _tick(labelled, d.FRAME_ASSETS, resources) == []


def test_changed_settings_or_model_make_the_dependent_stages_stale(labelled: dict) -> None:
    no_nms = _resources(labelled, labeling=LabelingSettings.from_overrides({"nms.enabled": False}))
    assert _scenes(_tick(labelled, d.FRAME_ASSETS, no_nms)) == {s: ["fused_pseudo_labels", "nms_cuboids"] for s in SCENES}
    noisier = _resources(labelled, detector=Detector2D(backend="oracle", oracle_noise=0.1))
    downstream_of_2d = ["camera_detections", "camera_masks", "frame_cuboids", "fused_pseudo_labels", "nms_cuboids"]
    assert _scenes(_tick(labelled, d.FRAME_ASSETS, noisier)) == {s: downstream_of_2d for s in SCENES}
    # runtime-only fields (device, batch size) change nothing
    assert _tick(labelled, d.FRAME_ASSETS, _resources(labelled, detector=Detector2D(backend="oracle", batch_size=2))) == []


def test_a_changed_input_of_one_frame_makes_its_scene_stale(labelled: dict) -> None:
    instance = labelled["instance"]
    resources = _resources(labelled)
    instance.report_runless_asset_event(dg.AssetMaterialization(
        "frame_cuboids", partition=str(frame_partition_key("synth-0000", 1)), tags={"dagster/data_version": "edited",
                                                                                   "dagster/code_version": "2"}))
    requests = _tick(labelled, d.FRAME_ASSETS, resources)
    assert _scenes(requests) == {"synth-0000": ["frame_cuboids", "fused_pseudo_labels", "nms_cuboids"]}
    _run(labelled, d.LABELING_ASSETS, resources, requests[0])
    assert _tick(labelled, d.FRAME_ASSETS, resources) == []


def test_a_refit_calibration_makes_every_scene_s_fusion_stale(labelled: dict) -> None:
    instance = labelled["instance"]
    resources = _resources(labelled)
    instance.report_runless_asset_event(dg.AssetMaterialization("fusion_calibration", tags={"dagster/data_version": "refit"}))
    requests = _tick(labelled, d.FRAME_ASSETS, resources)
    assert _scenes(requests) == {s: ["fused_pseudo_labels"] for s in SCENES}
    for request in requests:
        _run(labelled, d.LABELING_ASSETS, resources, request)
    assert _tick(labelled, d.FRAME_ASSETS, resources) == []


def test_a_changed_log_makes_its_scene_stale_once_re_ingested(labelled: dict) -> None:
    instance, resources = labelled["instance"], _resources(labelled)
    config = SynthConfig().with_overrides(num_keyframes=2, image_width=320, image_height=180)
    generate_scene(labelled["logs"] / "synth-0001.mcap", config, seed=5, name="synth-0001", overwrite=True)
    manifest = dg.materialize(d.LABELING_ASSETS, selection=d.SCENE_ASSETS, instance=instance, resources=resources,
                              partition_key="synth-0001")
    assert [e.partition for e in manifest.get_asset_materialization_events()] == ["synth-0001"]
    requests = _tick(labelled, d.FRAME_ASSETS, resources)
    assert set(_scenes(requests)) == {"synth-0001"} and len(_scenes(requests)["synth-0001"]) == len(d.FRAME_ASSETS)
    _run(labelled, d.LABELING_ASSETS, resources, requests[0])
    assert _tick(labelled, d.FRAME_ASSETS, resources) == []

def test_the_version_tags_read_are_dagsters_own() -> None:
    """assets.staleness names Dagster's materialization tags itself (no private import at run time)."""
    from assets import staleness
    from tests.dagster_internals import dagster_tags

    key = dg.AssetKey(["frame_cuboids"])
    assert (staleness.CODE_VERSION_TAG, staleness.DATA_VERSION_TAG) == (dagster_tags.CODE_VERSION_TAG, dagster_tags.DATA_VERSION_TAG)
    assert staleness.get_input_data_version_tag(key) == dagster_tags.get_input_data_version_tag(key)

