"""Sensors that register scenes from the log directory and chain the per-scene runs.

scene_log_sensor: new or changed `<scene>.mcap` -> add scene (and frame) partitions, run
ingest_job for that scene. The cursor (scene -> file version) is stored by Dagster, so it
survives restarts; a changed file is re-ingested. A badly named or invalid log is reported
once (per version) and skipped; an incomplete one (still being copied: no end magic yet) is
reported once and tried again every tick until it is whole, or `rejected` once it has stayed
unchanged for $CM3D_INCOMPLETE_LOG_TIMEOUT_S (default 3600 s; 0 = wait forever); the others are
registered meanwhile.
A report is a line in the tick log and an observation of scene_manifest (on the scene's
partition, none for a bad name) with the file, its status and the problem, so the asset's page
in the UI lists every log that was not registered and why.
A log whose scene_manifest was already materialized from that same file version (by `cm3d
label` or `cm3d demo`, which run the DAG without the daemon) is taken as ingested, not run again.
scene_frames_sensor: a scene_manifest materialization -> one frames_job run over all frames of
that scene (a single-run partition range), unless the scene's frames were already labeled after
that manifest (a local run did it).
scene_rollup_sensor: a successful frames_job run -> scene_rollup_job for its scene.
"""

import json
import os
import time
from collections.abc import Callable

import dagster as dg

from assets.partitions import FRAME_KEYS, SCENES, AssetJob, frame_partition_key, missing_frame_keys
from assets.run_order import FRAMES_JOB, INGEST_JOB, ROLLUP_JOB, step_request
from assets.scenes import LOG_VERSIONS
from cm3d_pipeline.errors import Cm3dError, IncompleteLogError
from cm3d_pipeline.scenes import SCENE_NAME_RULE, changed_logs, frame_key
from cm3d_pipeline.sensors.reader import SceneLog
from resources.label_store import split_partition_key
from resources.sensor_logs import SensorLogStore

RANGE_START_TAG = "dagster/asset_partition_range_start"
SKIPPED_KEY = "~skipped"  # cursor entry of badly named files already reported ("~" cannot start a scene name)
PENDING_KEY = "~pending"  # cursor entry of logs still being written (incomplete): scene -> [version, first seen at it, epoch s]
INCOMPLETE_TIMEOUT_ENV = "CM3D_INCOMPLETE_LOG_TIMEOUT_S"
DEFAULT_INCOMPLETE_TIMEOUT_S = 3600.0

def _report(path: object, status: str, problem: str, scene: str | None = None) -> dg.AssetObservation:
    """The scene_manifest observation that records a log that was not registered."""
    return dg.AssetObservation(asset_key="scene_manifest", partition=scene,
                               metadata={"log": str(path), "status": status, "problem": problem})


def _waiting_since(entry: object, version: str, now: float) -> float:
    """When an incomplete log was first seen at its current version (`entry`: the cursor's
    [version, since]); `now` when it is new or has grown since."""
    if isinstance(entry, list) and len(entry) == 2 and entry[0] == version:
        return float(entry[1])
    return now


def incomplete_timeout_s() -> float:
    """How long an incomplete log may stay unchanged before it is rejected: $CM3D_INCOMPLETE_LOG_TIMEOUT_S (0 = forever)."""
    text = os.environ.get(INCOMPLETE_TIMEOUT_ENV, "").strip() or str(DEFAULT_INCOMPLETE_TIMEOUT_S)
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value >= 0:
        raise Cm3dError(f"${INCOMPLETE_TIMEOUT_ENV}={text!r}: expected a number of seconds >= 0 (0 = wait forever)")
    return value


def build_scene_log_sensor(ingest_job: AssetJob, minimum_interval_seconds: int = 30,
                           incomplete_timeout_s: float = DEFAULT_INCOMPLETE_TIMEOUT_S,
                           clock: Callable[[], float] = time.time) -> dg.SensorDefinition:
    """The discovery sensor, launching `ingest_job` per new or changed scene.

    A log that stays incomplete and unchanged (same size and mtime or ETag) for
    `incomplete_timeout_s` (0 = forever) becomes `rejected` with the reason; it is tried again
    when it changes.
    """

    @dg.sensor(job=ingest_job, minimum_interval_seconds=minimum_interval_seconds, default_status=dg.DefaultSensorStatus.RUNNING)
    def scene_log_sensor(context: dg.SensorEvaluationContext, sensor_logs: SensorLogStore) -> dg.SensorResult:
        seen: dict[str, str] = json.loads(context.cursor) if context.cursor else {}
        reported: dict[str, str] = seen.pop(SKIPPED_KEY, {})
        skipped: list = []
        try:
            found = sensor_logs.discover(skipped)
        except Cm3dError as exc:
            return dg.SensorResult(skip_reason=str(exc), cursor=context.cursor)
        events: list[dg.AssetObservation] = []
        for log_file in skipped:  # each badly named file once (again only if it changes); the others go on
            if reported.get(log_file.path.name) != log_file.version:
                context.log.error(f"not registering {log_file.path}: {SCENE_NAME_RULE}; rename the file")
                events.append(_report(log_file.path, "badly named", f"{SCENE_NAME_RULE}; rename the file"))
        reported = {f.path.name: f.version for f in skipped}
        waiting: dict[str, object] = seen.pop(PENDING_KEY, {})
        still_waiting: dict[str, list] = {}
        now = clock()
        new_scenes, frame_counts, run_requests = [], {}, []
        known = set(context.instance.get_dynamic_partitions(SCENES.name))
        for log_file in changed_logs(found, seen):
            if log_file.scene in known and _ingested(context.instance, log_file.scene, log_file.version):
                seen[log_file.scene] = log_file.version  # a local run ingested this version: nothing to do
                continue
            try:
                with SceneLog(log_file.path) as log:
                    frame_counts[log_file.scene] = log.num_keyframes
            except IncompleteLogError as exc:  # still being copied (or truncated): tried again every tick, reported once
                if log_file.scene not in waiting:
                    context.log.warning(f"waiting for {log_file.path}: {exc.problem}; it is registered once complete")
                    events.append(_report(log_file.path, "waiting", exc.problem, log_file.scene))
                since = _waiting_since(waiting.get(log_file.scene), log_file.version, now)
                if incomplete_timeout_s > 0 and now - since >= incomplete_timeout_s:  # stopped growing: given up on
                    seen[log_file.scene] = log_file.version
                    problem = (f"{exc.problem}; unchanged for {now - since:.0f} s (limit {incomplete_timeout_s:g} s, "
                               f"${INCOMPLETE_TIMEOUT_ENV}); re-copy the file")
                    context.log.error(f"not registering {log_file.path}: {problem}")
                    events.append(_report(log_file.path, "rejected", problem, log_file.scene))
                    continue
                still_waiting[log_file.scene] = [log_file.version, since]
                continue
            except Cm3dError as exc:  # a bad log must not stop discovery of the others; reported once per version
                seen[log_file.scene] = log_file.version
                context.log.error(f"not registering {log_file.path}: {exc}")
                events.append(_report(log_file.path, "rejected", str(exc), log_file.scene))
                continue
            seen[log_file.scene] = log_file.version
            if log_file.scene not in known:
                new_scenes.append(log_file.scene)
            run_requests.append(step_request(INGEST_JOB, log_file.scene, run_key=f"{log_file.scene}@{log_file.version}"))
        existing_frames = context.instance.get_dynamic_partitions(FRAME_KEYS.name)
        frames = missing_frame_keys(existing_frames, max(frame_counts.values(), default=0))
        requests = []
        if new_scenes:
            requests.append(SCENES.build_add_request(new_scenes))
        if frames:
            requests.append(FRAME_KEYS.build_add_request(frames))
        cursor = {**seen, **({SKIPPED_KEY: reported} if reported else {}), **({PENDING_KEY: still_waiting} if still_waiting else {})}
        return dg.SensorResult(run_requests=run_requests, dynamic_partitions_requests=requests, asset_events=events,
                               cursor=json.dumps(cursor, sort_keys=True),
                               skip_reason=None if run_requests else f"no new or changed logs in {sensor_logs.directory}")

    return scene_log_sensor

def _ingested(instance: dg.DagsterInstance, scene: str, version: str) -> bool:
    """Whether the scene's latest scene_manifest was made from this version of its log."""
    records = instance.fetch_materializations(
        dg.AssetRecordsFilter(asset_key=dg.AssetKey("scene_manifest"), asset_partitions=[scene]), limit=1).records
    if not records or records[0].asset_materialization is None:
        return False
    versions = records[0].asset_materialization.metadata.get(LOG_VERSIONS)
    return versions is not None and versions.value.get(scene) == version


def _labeled_since(instance: dg.DagsterInstance, scene: str, storage_id: int, last_frame_asset: dg.AssetKey) -> bool:
    """Whether the scene's first keyframe got `last_frame_asset` after the manifest materialization `storage_id`."""
    return bool(instance.fetch_materializations(
        dg.AssetRecordsFilter(asset_key=last_frame_asset, asset_partitions=[str(frame_partition_key(scene, 0))],
                              after_storage_id=storage_id),
        limit=1).records)


def build_scene_frames_sensor(frames_job: AssetJob, minimum_interval_seconds: int = 30,
                              last_frame_asset: str = "fused_pseudo_labels") -> dg.SensorDefinition:
    """Launch `frames_job` over all frames of each scene whose manifest was materialized.

    The cursor is the storage id of the last manifest materialization handled, so every
    scene gets its run even when several manifests land between two ticks. A scene whose first
    keyframe already has `last_frame_asset` newer than the manifest is skipped (labeled locally).
    """

    @dg.sensor(job=frames_job, minimum_interval_seconds=minimum_interval_seconds, default_status=dg.DefaultSensorStatus.RUNNING)
    def scene_frames_sensor(context: dg.SensorEvaluationContext) -> dg.SensorResult:
        after = int(context.cursor) if context.cursor else None
        records = context.instance.fetch_materializations(
            dg.AssetRecordsFilter(asset_key=dg.AssetKey("scene_manifest"), after_storage_id=after), limit=1000, ascending=True
        ).records
        requests = []
        for record in records:
            after = record.storage_id
            scene = record.partition_key
            metadata = record.asset_materialization.metadata if record.asset_materialization else {}
            counts = metadata.get("keyframes_per_scene")
            num_frames = counts.value.get(scene) if counts is not None and scene else None
            if not num_frames:
                context.log.warning(f"scene_manifest materialization {record.storage_id} has no keyframe count for {scene!r}")
                continue
            if _labeled_since(context.instance, scene, record.storage_id, dg.AssetKey(last_frame_asset)):
                continue
            requests.append(step_request(FRAMES_JOB, scene, num_frames, run_key=f"{scene}@{record.storage_id}"))
        return dg.SensorResult(run_requests=requests, cursor=str(after) if after is not None else None,
                               skip_reason=None if requests else "no new scene_manifest materializations")

    return scene_frames_sensor


def build_scene_rollup_sensor(frames_job: AssetJob, rollup_job: AssetJob) -> dg.SensorDefinition:
    """Launch `rollup_job` for the scene of each successful `frames_job` run."""

    @dg.run_status_sensor(run_status=dg.DagsterRunStatus.SUCCESS, monitored_jobs=[frames_job], request_job=rollup_job,
                          default_status=dg.DefaultSensorStatus.RUNNING)
    def scene_rollup_sensor(context: dg.RunStatusSensorContext):
        start = context.dagster_run.tags.get(RANGE_START_TAG) or context.dagster_run.tags.get("dagster/partition")
        if not start:
            return dg.SkipReason("frames run without a partition tag")
        scene, _ = split_partition_key(start)
        return step_request(ROLLUP_JOB, scene, run_key=f"{scene}@{context.dagster_run.run_id}")

    return scene_rollup_sensor

__all__ = ["build_scene_log_sensor", "build_scene_frames_sensor", "build_scene_rollup_sensor", "frame_key"]
