"""The code location loads, and its assets, IO manager and sensors work on tiny logs."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import dagster as dg
import pytest

from assets.partitions import FRAME_KEYS, SCENES, frame_partition_key, register_scene_partitions
from cm3d_pipeline.orchestration import definitions as d
from resources.sensor_logs import SensorLogStore
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.orchestration.local_runs import run_scenes
from tests.tiny_logs import write_tiny_log


@pytest.fixture()
def logs(tmp_path: Path) -> Path:
    log_dir = tmp_path / "logs"
    write_tiny_log(log_dir / "tiny-a.mcap", scene="tiny-a", num_keyframes=3)
    write_tiny_log(log_dir / "tiny-b.mcap", scene="tiny-b", num_keyframes=2, seed=1)
    return log_dir


@pytest.fixture()
def instance():
    with dg.instance_for_test() as inst:
        yield inst


@pytest.fixture(scope="module")
def labelled(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Both tiny scenes labelled by run_scenes on one instance (kept for the module; tests write no labels)."""
    root = tmp_path_factory.mktemp("labelled")
    write_tiny_log(root / "logs" / "tiny-a.mcap", scene="tiny-a", num_keyframes=3)
    write_tiny_log(root / "logs" / "tiny-b.mcap", scene="tiny-b", num_keyframes=2, seed=1)
    with dg.instance_for_test() as inst:
        results = run_scenes(inst, root / "logs", root / "labels")
        yield {"instance": inst, "logs": root / "logs", "labels": root / "labels", "results": results}


def test_definitions_load() -> None:
    repo = d.code_location().get_repository_def()
    keys = {k.to_user_string() for k in repo.asset_graph.get_all_asset_keys()}
    assert {"scene_manifest", "ground_truth_boxes", "scene_ground_truth"} <= keys
    assert {s.name for s in repo.sensor_defs} == {"scene_log_sensor", "scene_frames_sensor", "scene_rollup_sensor", "training_chain_sensor"}
    # the training DAG's asset and job names are contracts
    assert {"training_split", "pretrained_detector", "finetuned_detector", "scratch_detector", "detector_predictions",
            "self_training_labels", "self_trained_detector", "detector_eval"} <= keys
    assert {"training_job", "pretrain_job", "finetune_job", "self_training_labels_job", "self_train_job",
            "detector_eval_job"} <= {j.name for j in repo.get_all_jobs()}


def test_the_code_location_adds_the_camera_students_named_in_cm3d_training_models(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(d.MODELS_ENV, "bevfusion-c, centerpoint,bevfusion")
    repo = d.code_location().get_repository_def()
    graph = repo.asset_graph
    keys = {k.to_user_string() for k in graph.get_all_asset_keys()}
    assert {"bevfusion_pretrained_detector", "bevfusion_finetuned_detector", "bevfusion_c_detector_eval", "pretrained_detector"} <= keys
    # lineage: BEVFusion's pre-training starts from CenterPoint's, both camera graphs read its split
    assert dg.AssetKey("pretrained_detector") in graph.get(dg.AssetKey("bevfusion_pretrained_detector")).parent_keys
    assert dg.AssetKey("training_split") in graph.get(dg.AssetKey("bevfusion_c_pretrained_detector")).parent_keys
    assert {"training_chain_sensor", "bevfusion_training_chain_sensor", "bevfusion_c_training_chain_sensor"} <= {s.name for s in repo.sensor_defs}
    assert {"training_job", "bevfusion_training_job", "bevfusion_c_detector_eval_job"} <= {j.name for j in repo.get_all_jobs()}
    monkeypatch.setenv(d.MODELS_ENV, "bevfusion")
    with pytest.raises(ValueError, match=r"\$CM3D_TRAINING_MODELS: 'bevfusion' must include centerpoint"):
        d.code_location()


@pytest.mark.slow
def test_run_scenes_stores_one_file_per_frame(labelled: dict) -> None:
    instance, labels, results = labelled["instance"], labelled["labels"], labelled["results"]
    assert [(r.scene, r.num_frames) for r in results] == [("tiny-a", 3), ("tiny-b", 2)]
    store = LabelStore(labels)
    assert store.frames("ground_truth_boxes", "tiny-a") == ["000", "001", "002"]
    assert store.frames("ground_truth_boxes", "tiny-b") == ["000", "001"]  # frame 002 does not exist there
    assert store.read("scene_manifest", "tiny-a")["num_keyframes"] == 3
    gt = store.read("scene_ground_truth", "tiny-a")
    assert gt.num_rows == 3 and gt.column("frame").to_pylist() == [0, 1, 2]
    # Dagster knows each partition as materialized.
    mats = instance.get_materialized_partitions(dg.AssetKey("ground_truth_boxes"))
    assert str(frame_partition_key("tiny-b", 1)) in mats and "001|tiny-b" in mats


@pytest.mark.slow
def test_a_frames_run_plans_each_asset_once_not_once_per_frame(labelled: dict) -> None:
    """Dagster's bookkeeping switches (orchestration.bookkeeping) are on in the local runs: a scene's frames
    run writes one ASSET_MATERIALIZATION_PLANNED per asset, carrying its frames, and one materialization per frame."""
    instance = labelled["instance"]
    frames_runs = [r for r in instance.get_runs() if r.tags.get("dagster/asset_partition_range_start") == "000|tiny-a"]
    assert frames_runs, [dict(r.tags) for r in instance.get_runs()]
    planned = instance.all_logs(frames_runs[0].run_id, of_type=dg.DagsterEventType.ASSET_MATERIALIZATION_PLANNED)
    materialized = instance.all_logs(frames_runs[0].run_id, of_type=dg.DagsterEventType.ASSET_MATERIALIZATION)
    frame_assets = {e.dagster_event.asset_key for e in materialized}
    assert len(planned) == len(frame_assets) and len(materialized) == 3 * len(frame_assets)  # tiny-a has 3 keyframes


def test_the_code_location_and_local_runs_set_the_bookkeeping_switches_unless_set(monkeypatch: pytest.MonkeyPatch) -> None:
    from cm3d_pipeline.orchestration import bookkeeping

    monkeypatch.delenv(bookkeeping.PLANNED_SUBSET_ENV, raising=False)
    monkeypatch.setenv(bookkeeping.EVENT_BATCH_ENV, "7")  # a deployment's own choice wins
    d.code_location()
    assert os.environ[bookkeeping.PLANNED_SUBSET_ENV] == "1" and os.environ[bookkeeping.EVENT_BATCH_ENV] == "7"


@pytest.mark.slow
def test_frame_a_scene_does_not_have_fails_clearly(labelled: dict) -> None:
    instance, logs, labels = labelled["instance"], labelled["logs"], labelled["labels"]
    resources = d.build_resources(log_dir=str(logs), label_root=str(labels))
    with pytest.raises(Exception, match="scene tiny-b has only 2 keyframes"):
        dg.materialize(d.FRAME_ASSETS + d.SCENE_ASSETS, selection=d.FRAME_ASSETS, instance=instance, resources=resources,
                       partition_key="002|tiny-b")
    assert LabelStore(labels).find("ground_truth_boxes", "tiny-b", "002") is None


def test_rollup_refuses_incomplete_frames(logs: Path, tmp_path: Path, instance: dg.DagsterInstance) -> None:
    labels = tmp_path / "labels"
    run_scenes(instance, logs, labels, scenes=["tiny-a"])
    (labels / "ground_truth_boxes" / "tiny-a" / "001.parquet").unlink()
    resources = d.build_resources(log_dir=str(logs), label_root=str(labels))
    with pytest.raises(Exception, match=r"ground_truth_boxes is not materialized for frames \['001'\]"):
        dg.materialize(d.ROLLUP_ASSETS + d.FRAME_ASSETS + d.SCENE_ASSETS, selection=d.ROLLUP_ASSETS, instance=instance,
                       resources=resources, partition_key="tiny-a")


def _tick(sensor: dg.SensorDefinition, instance: dg.DagsterInstance, cursor: str | None, logs: Path) -> dg.SensorResult:
    """Call the sensor function and apply its partition requests, as the daemon would."""
    ctx = dg.build_sensor_context(instance=instance, cursor=cursor, resources={"sensor_logs": SensorLogStore(log_dir=str(logs))})
    result = sensor(ctx)
    for request in result.dynamic_partitions_requests or []:
        instance.add_dynamic_partitions(request.partitions_def_name, list(request.partition_keys))
    return result


def test_discovery_sensor_registers_new_and_changed_logs(logs: Path, instance: dg.DagsterInstance) -> None:
    sensor = d.code_location().get_sensor_def("scene_log_sensor")
    first = _tick(sensor, instance, None, logs)
    assert sorted(r.partition_key for r in first.run_requests) == ["tiny-a", "tiny-b"]
    assert instance.get_dynamic_partitions(SCENES.name) == ["tiny-a", "tiny-b"]
    assert instance.get_dynamic_partitions(FRAME_KEYS.name) == ["000", "001", "002"]
    # Same files: nothing to do; the cursor carries over (as after a daemon restart).
    again = _tick(sensor, instance, first.cursor, logs)
    assert not again.run_requests and "no new or changed logs" in again.skip_reason.skip_message
    # A new scene with more frames and a rewritten old one.
    write_tiny_log(logs / "tiny-c.mcap", scene="tiny-c", num_keyframes=5)
    write_tiny_log(logs / "tiny-a.mcap", scene="tiny-a", num_keyframes=4, seed=7, overwrite=True)
    third = _tick(sensor, instance, again.cursor, logs)
    assert sorted(r.partition_key for r in third.run_requests) == ["tiny-a", "tiny-c"]
    assert len({r.run_key for r in first.run_requests + third.run_requests}) == 4
    assert instance.get_dynamic_partitions(FRAME_KEYS.name) == ["000", "001", "002", "003", "004"]
    assert set(json.loads(third.cursor)) == {"tiny-a", "tiny-b", "tiny-c"}


def test_discovery_sensor_skips_a_corrupt_log_but_registers_the_rest(logs: Path, instance: dg.DagsterInstance) -> None:
    (logs / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 100 + b"\x89MCAP0\r\n")  # whole, but garbage
    sensor = d.code_location().get_sensor_def("scene_log_sensor")
    result = _tick(sensor, instance, None, logs)
    assert sorted(r.partition_key for r in result.run_requests) == ["tiny-a", "tiny-b"]
    assert "broken" not in instance.get_dynamic_partitions(SCENES.name)
    (report,) = result.asset_events  # on the scene_manifest page: which file, why
    assert report.asset_key == dg.AssetKey("scene_manifest") and report.partition == "broken"
    assert report.metadata["status"].value == "rejected" and "broken.mcap" in report.metadata["log"].value
    assert "MCAP" in report.metadata["problem"].value
    assert not _tick(sensor, instance, result.cursor, logs).asset_events  # reported once


def test_an_unreadable_log_is_reported_and_the_others_are_registered(logs: Path, instance: dg.DagsterInstance,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    from cm3d_pipeline.sensors import reader

    real_open = reader.open_for_reading

    def refuse_one(path):  # as a file without read permission, or a failing disk, answers
        if Path(path).name == "tiny-a.mcap":
            raise PermissionError(13, "Permission denied")
        return real_open(path)

    monkeypatch.setattr(reader, "open_for_reading", refuse_one)
    result = _tick(d.code_location().get_sensor_def("scene_log_sensor"), instance, None, logs)
    assert [r.partition_key for r in result.run_requests] == ["tiny-b"]
    (report,) = result.asset_events
    assert report.partition == "tiny-a" and report.metadata["status"].value == "rejected"
    assert "cannot be read (PermissionError: Permission denied)" in report.metadata["problem"].value


def test_a_badly_named_log_is_reported_once_and_the_others_are_registered(logs: Path, instance: dg.DagsterInstance,
                                                                          capsys: pytest.CaptureFixture) -> None:
    import shutil

    shutil.copy(logs / "tiny-a.mcap", logs / "drive 01.mcap")
    sensor = d.code_location().get_sensor_def("scene_log_sensor")
    capsys.readouterr()
    first = _tick(sensor, instance, None, logs)
    assert sorted(r.partition_key for r in first.run_requests) == ["tiny-a", "tiny-b"]
    assert instance.get_dynamic_partitions(SCENES.name) == ["tiny-a", "tiny-b"]
    reports = [line for line in capsys.readouterr().err.splitlines() if "drive 01.mcap" in line]
    assert len(reports) == 1 and "ERROR" in reports[0] and "a scene name is" in reports[0] and "rename the file" in reports[0]
    (report,) = first.asset_events
    assert report.partition is None and report.metadata["status"].value == "badly named"
    again = _tick(sensor, instance, first.cursor, logs)  # the next tick: nothing new, nothing reported again
    assert not again.run_requests and "drive 01" not in capsys.readouterr().err
    (logs / "drive 01.mcap").rename(logs / "drive-01.mcap")  # renamed: registered, and no longer reported
    third = _tick(sensor, instance, again.cursor, logs)
    assert [r.partition_key for r in third.run_requests] == ["drive-01"] and "~skipped" not in json.loads(third.cursor)


def test_a_log_still_being_copied_is_reported_once_and_registered_when_whole(logs: Path, tmp_path: Path,
                                                                             instance: dg.DagsterInstance,
                                                                             capsys: pytest.CaptureFixture) -> None:
    whole = write_tiny_log(tmp_path / "source" / "growing.mcap", scene="growing", num_keyframes=2)
    data = whole.read_bytes()
    target = logs / "growing.mcap"
    sensor = d.code_location().get_sensor_def("scene_log_sensor")
    capsys.readouterr()
    cursor = None
    first_events: list = []
    for fraction in (0.4, 0.8):  # two ticks while the copy grows
        target.write_bytes(data[: int(len(data) * fraction)])
        result = _tick(sensor, instance, cursor, logs)
        cursor = result.cursor
        first_events += result.asset_events
        assert "growing" not in [r.partition_key for r in result.run_requests]
    waits = [line for line in capsys.readouterr().err.splitlines() if "growing.mcap" in line]
    assert len(waits) == 1 and "WARNING" in waits[0] and "waiting for" in waits[0] and "registered once complete" in waits[0]
    reports = [e for e in first_events if e.partition == "growing"]
    assert len(reports) == 1 and reports[0].metadata["status"].value == "waiting"
    assert "growing" not in instance.get_dynamic_partitions(SCENES.name)
    target.write_bytes(data)  # the copy finished
    done = _tick(sensor, instance, cursor, logs)
    assert [r.partition_key for r in done.run_requests] == ["growing"] and "~pending" not in json.loads(done.cursor)
    assert "growing" in instance.get_dynamic_partitions(SCENES.name)


def test_frames_sensor_requests_the_whole_scene(logs: Path, tmp_path: Path, instance: dg.DagsterInstance) -> None:
    register_scene_partitions(instance, {"tiny-a": 3, "tiny-b": 2})
    resources = d.build_resources(log_dir=str(logs), label_root=str(tmp_path / "labels"))
    for scene in ("tiny-a", "tiny-b"):  # two manifests land between ticks
        dg.materialize(d.SCENE_ASSETS, instance=instance, partition_key=scene, resources=resources)
    sensor = d.code_location().get_sensor_def("scene_frames_sensor")
    result = sensor(dg.build_sensor_context(instance=instance))
    ranges = [(r.tags["dagster/asset_partition_range_start"], r.tags["dagster/asset_partition_range_end"]) for r in result.run_requests]
    assert ranges == [("000|tiny-a", "002|tiny-a"), ("000|tiny-b", "001|tiny-b")]
    again = sensor(dg.build_sensor_context(instance=instance, cursor=result.cursor))
    assert not again.run_requests


def test_rollup_sensor_requests_the_scene_of_a_finished_frames_run(logs: Path, tmp_path: Path, instance: dg.DagsterInstance) -> None:
    from assets.partitions import scene_frame_range_tags

    register_scene_partitions(instance, {"tiny-a": 3})
    resources = d.build_resources(log_dir=str(logs), label_root=str(tmp_path / "labels"))
    dg.materialize(d.SCENE_ASSETS, instance=instance, partition_key="tiny-a", resources=resources)
    frames = dg.materialize(d.FRAME_ASSETS + d.SCENE_ASSETS, selection=d.FRAME_ASSETS, instance=instance, resources=resources,
                            tags=scene_frame_range_tags("tiny-a", 3))
    event = next(e.dagster_event for e in instance.all_logs(frames.run_id)
                 if e.dagster_event is not None and e.dagster_event.event_type_value == "PIPELINE_SUCCESS")
    ctx = dg.build_run_status_sensor_context(sensor_name="scene_rollup_sensor", dagster_event=event, dagster_instance=instance,
                                             dagster_run=instance.get_run_by_id(frames.run_id))
    request = d.code_location().get_sensor_def("scene_rollup_sensor")(ctx)
    assert request.partition_key == "tiny-a" and frames.run_id in request.run_key


def test_the_code_location_has_its_schedules_and_checks() -> None:
    from cm3d_pipeline.orchestration import definitions as d

    schedules = {s.name: s for s in d.code_location().schedules}
    assert set(schedules) == {"relabel_schedule", "training_schedule"}
    assert schedules["relabel_schedule"].cron_schedule == "0 2 * * *"
    assert schedules["relabel_schedule"].default_status == dg.DefaultScheduleStatus.RUNNING
    assert schedules["training_schedule"].job_name == "training_job"
    checked = {k.asset_key.path[-1] for k in d.code_location().resolve_asset_graph().asset_check_keys}
    assert {a.key.path[-1] for a in d.FRAME_ASSETS} <= checked


def test_resource_settings_file_round_trips_and_names_bad_fields(tmp_path: Path) -> None:
    from cm3d_pipeline.errors import Cm3dError
    from resources.models import Detector2D, Segmenter
    from resources.settings_file import load_resource_settings, save_resource_settings, settings_path

    save_resource_settings(tmp_path, detector=Detector2D(backend="oracle", oracle_noise=0.05), segmenter=Segmenter(backend="box"),
                           labeling={"nms.enabled": False})
    loaded = load_resource_settings(tmp_path)
    assert loaded["detector"].oracle_noise == 0.05 and loaded["segmenter"].backend == "box"
    assert loaded["labeling"].build().nms.enabled is False
    settings_path(tmp_path).write_text(json.dumps({"detector": {"backend": "oracle", "thresh": 1}}))
    with pytest.raises(Cm3dError, match=r"resources.json: detector.thresh is not a Detector2D field"):
        load_resource_settings(tmp_path)
    settings_path(tmp_path).write_text(json.dumps({"labeling": {"nms.bogus": 1}}))
    with pytest.raises(Cm3dError, match="nms.bogus"):
        load_resource_settings(tmp_path)
    assert load_resource_settings(tmp_path / "none") == {}


def test_a_log_that_stops_growing_while_incomplete_is_rejected_after_the_timeout(logs: Path, tmp_path: Path,
                                                                                 instance: dg.DagsterInstance) -> None:
    from assets.discovery import build_scene_log_sensor

    data = write_tiny_log(tmp_path / "source" / "stalled.mcap", scene="stalled", num_keyframes=2).read_bytes()
    target = logs / "stalled.mcap"
    now = [1000.0]
    sensor = build_scene_log_sensor(d.code_location().resolve_job_def("ingest_job"), incomplete_timeout_s=600, clock=lambda: now[0])
    statuses = []
    cursor = None
    for fraction, t in ((0.3, 1000.0), (0.5, 1500.0), (0.5, 2000.0), (0.5, 2101.0), (0.5, 2200.0)):
        size = int(len(data) * fraction)
        if not target.exists() or target.stat().st_size != size:  # rewritten only when it grows: same mtime otherwise
            target.write_bytes(data[:size])
        now[0] = t
        result = _tick(sensor, instance, cursor, logs)
        cursor = result.cursor
        statuses += [(t, e.metadata["status"].value, e.metadata["problem"].value) for e in result.asset_events if e.partition == "stalled"]
    # waiting once; it grew at t=1500, so the 600 s count from there: rejected at 2101, not reported again
    assert [(t, s) for t, s, _ in statuses] == [(1000.0, "waiting"), (2101.0, "rejected")], statuses
    assert "unchanged for 601 s" in statuses[1][2] and "CM3D_INCOMPLETE_LOG_TIMEOUT_S" in statuses[1][2]
    target.write_bytes(data)  # copied again, whole: registered
    now[0] = 2300.0
    done = _tick(sensor, instance, cursor, logs)
    assert [r.partition_key for r in done.run_requests] == ["stalled"]


def test_frame_metadata_lands_per_partition_and_names_a_key_the_run_does_not_target(instance) -> None:
    from assets._frames import add_frame_metadata
    from assets.partitions import FRAMES, scene_frame_range_tags
    from cm3d_pipeline.errors import PartitionError

    @dg.asset(partitions_def=FRAMES, io_manager_key="mem")
    def per_frame(context):  # unannotated: this module postpones annotations
        for key in context.partition_keys:
            add_frame_metadata(context, key, {"frame_of": key.split("|")[0]})
        with pytest.raises(PartitionError, match="002|scene-x"):
            add_frame_metadata(context, "002|scene-x", {"frame_of": "002"})
        return {key: 1 for key in context.partition_keys}

    register_scene_partitions(instance, {"scene-x": 3})
    result = dg.materialize([per_frame], instance=instance, resources={"mem": dg.InMemoryIOManager()},
                            tags=scene_frame_range_tags("scene-x", 2))
    meta = {e.partition: e.event_specific_data.materialization.metadata["frame_of"].value
            for e in result.get_asset_materialization_events()}
    assert meta == {"000|scene-x": "000", "001|scene-x": "001"}


def test_the_sqlite_event_log_bookkeeping_replaces_is_where_it_says() -> None:
    from cm3d_pipeline.orchestration import bookkeeping
    from tests import dagster_internals as internals

    cls = internals.SqliteEventLogStorage
    assert bookkeeping.SQLITE_EVENT_LOG_CLASS == (cls.__module__, cls.__name__)
    assert bookkeeping.SQLITE_INDEX_SHARD == internals.SQLITE_INDEX_SHARD
    assert bookkeeping.SQLITE_BUSY_TIMEOUT_S == internals.SQLITE_BUSY_TIMEOUT_SECONDS
    assert all(callable(getattr(cls, name, None)) for name in ("_connect", "has_table", "dispose", "_initdb", "path_for_shard"))


def test_catalogue_answers_that_were_yes_are_remembered_and_a_no_is_asked_again() -> None:
    """bookkeeping._remember_schema: a table or column found stays found (migrations only add); one
    not found yet is asked again (a migration may add it); methods a storage lacks are left alone."""
    from cm3d_pipeline.orchestration import bookkeeping

    class Catalogue:
        def __init__(self) -> None:
            self.tables, self.asked = {"runs"}, []

        def has_table(self, name: str) -> bool:
            self.asked.append(name)
            return name in self.tables

    storage = Catalogue()
    bookkeeping._remember_schema(storage, ("has_table", "has_asset_key_col"))
    assert [storage.has_table("runs") for _ in range(3)] == [True] * 3 and storage.asked == ["runs"]
    assert storage.has_table("dynamic_partitions") is False and storage.has_table("dynamic_partitions") is False
    storage.tables.add("dynamic_partitions")  # `dagster instance migrate` added it
    assert storage.has_table("dynamic_partitions") and storage.has_table("dynamic_partitions")
    assert storage.asked == ["runs"] + ["dynamic_partitions"] * 3 and not hasattr(storage, "has_asset_key_col")


def test_within_a_run_each_partition_question_is_asked_once_and_a_change_clears_the_answers(instance) -> None:
    from cm3d_pipeline.orchestration.bookkeeping import partitions_fixed_for_run

    storage = instance.event_log_storage
    register_scene_partitions(instance, {"scene-a": 2})
    asked: list[tuple] = []
    ask = storage.has_dynamic_partition
    storage.__dict__["has_dynamic_partition"] = lambda *a: asked.append(a) or ask(*a)  # counts the queries made
    try:
        with partitions_fixed_for_run(instance):
            with partitions_fixed_for_run(instance):  # nested: the outer answers stand
                assert all(instance.has_dynamic_partition("scene", "scene-a") for _ in range(5))
            assert not instance.has_dynamic_partition("scene", "scene-b")
            frames = instance.get_dynamic_partitions("scene")
            frames.append("mutated by a caller")  # a caller's list is its own
            assert instance.get_dynamic_partitions("scene") == ["scene-a"]
            assert asked == [("scene", "scene-a"), ("scene", "scene-b")]
            instance.add_dynamic_partitions("scene", ["scene-b"])  # through this instance: answers cleared
            assert instance.has_dynamic_partition("scene", "scene-b") and instance.get_dynamic_partitions("scene") == ["scene-a", "scene-b"]
            assert asked[-1] == ("scene", "scene-b") and len(asked) == 3
        assert "get_dynamic_partitions" not in storage.__dict__ and "add_dynamic_partitions" not in storage.__dict__
        assert storage.__dict__["has_dynamic_partition"].__name__ == "<lambda>"  # what was there before is back
    finally:
        storage.__dict__.pop("has_dynamic_partition", None)


def test_local_runs_ask_each_partition_question_once_per_run_and_build_each_job_once(logs: Path, tmp_path: Path,
                                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """cm3d's local runs (local_runs.LocalRunner): Dagster's dozens of dynamic-partition lookups per
    run reach the event log once each, and a selection's job is built once for all scenes."""
    from cm3d_pipeline.orchestration import local_runs
    from tests import dagster_internals as internals

    asked: dict[tuple, int] = {}
    real = internals.SqliteEventLogStorage.has_dynamic_partition

    def counting(self, name: str, key: str) -> bool:
        asked[(name, key)] = asked.get((name, key), 0) + 1
        return real(self, name, key)

    monkeypatch.setattr(internals.SqliteEventLogStorage, "has_dynamic_partition", counting)
    built: list[tuple] = []
    build = local_runs.build_job

    def building(selection: list, resources: dict) -> dg.JobDefinition:
        built.append(tuple(a.key for a in selection))
        return build(selection, resources)

    monkeypatch.setattr(local_runs, "build_job", building)
    (tmp_path / "home").mkdir()
    with dg.instance_for_test(temp_dir=str(tmp_path / "home")) as inst:
        results = run_scenes(inst, logs, tmp_path / "labels", log_level="CRITICAL")
        runs = inst.get_runs()
    assert [r.scene for r in results] == ["tiny-a", "tiny-b"] and len(runs) == 7  # 3 per scene + the summary
    assert asked and max(asked.values()) <= 3, asked  # at most once in each of a scene's 3 runs
    assert len(built) == len(set(built)) == 4  # ingest, frames, rollup, summary: one job each


def _sqlite_schema(path: str) -> dict:
    """A SQLite database's tables and indexes, alembic revision and journal mode."""
    import sqlite3

    with contextlib.closing(sqlite3.connect(path)) as conn:
        return {"objects": sorted(conn.execute("SELECT type, name, sql FROM sqlite_master").fetchall(), key=str),
                "revision": conn.execute("SELECT version_num FROM alembic_version").fetchall(),
                "journal_mode": conn.execute("PRAGMA journal_mode").fetchone()[0]}


def test_pooled_sqlite_storage_keeps_engines_and_reads_back_every_event(logs: Path, tmp_path: Path, monkeypatch) -> None:
    """cm3d's local runs keep one engine per SQLite database (bookkeeping._SqliteEngines): the same
    events and materializations as Dagster's engine-per-query storage, a bounded number of open
    engines, and a wiped instance starts again from empty databases."""
    from cm3d_pipeline.orchestration import bookkeeping

    created: list[str] = []
    real = bookkeeping.create_engine
    monkeypatch.setattr(bookkeeping, "create_engine", lambda url, **kw: created.append(str(url)) or real(url, **kw))
    monkeypatch.setattr(bookkeeping, "SQLITE_RUN_ENGINES", 2)
    counts, schemas = {}, {}
    for pooled in (False, True):
        home = tmp_path / f"home-{pooled}"
        home.mkdir()
        with dg.instance_for_test(temp_dir=str(home)) as inst:
            if pooled:
                bookkeeping.pooled_connections(inst)
            else:
                bookkeeping._pooled.add(inst)  # as if already pooled: Dagster's own storage stays
            results = run_scenes(inst, logs, tmp_path / f"labels-{pooled}", scenes=["tiny-b"], log_level="CRITICAL")
            events = inst.get_event_records(dg.EventRecordsFilter(dg.DagsterEventType.ASSET_MATERIALIZATION), limit=10_000)
            counts[pooled] = (len(results), sorted((e.asset_key.to_user_string(), e.partition_key) for e in events))
            schemas[pooled] = _sqlite_schema(inst.event_log_storage.path_for_shard(results[0].run_ids[-1]))
            if pooled:
                engines = inst.event_log_storage._connect.__self__.engines
                assert len(engines) <= 1 + 2 and "index" in engines
                for engine in engines.values():  # WAL databases commit without an fsync each
                    with engine.connect() as conn:
                        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
                        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 1  # NORMAL (FULL is 2)
                inst.wipe()
                assert inst.get_event_records(dg.EventRecordsFilter(dg.DagsterEventType.ASSET_MATERIALIZATION), limit=10) == []
                run_scenes(inst, logs, tmp_path / "labels-again", scenes=["tiny-a"], log_level="CRITICAL")
                again = inst.get_event_records(dg.EventRecordsFilter(dg.DagsterEventType.ASSET_MATERIALIZATION), limit=10_000)
                assert {e.partition_key for e in again if e.asset_key.to_user_string() == "lidar_sweeps"} == {"000|tiny-a", "001|tiny-a", "002|tiny-a"}
    assert counts[True] == counts[False] and len(counts[True][1]) > 15
    # a run database copied from the empty one is the one Dagster creates: tables, indexes, revision, WAL
    assert schemas[True] == schemas[False] and schemas[True]["journal_mode"] == "wal" and schemas[True]["revision"]
    # one engine per database file and wipe, not one per query: a handful, against thousands of queries
    assert 0 < len(created) < 40
