"""Schedules: nightly re-labeling of the scenes whose stored labels are stale, weekly training.

`build_schedule_from_partitioned_job` refuses two dynamic partition dimensions, so the relabel
schedule is written by hand: per tick it reads which scenes have a missing or stale per-frame
partition (assets.staleness) and requests one frames run per such scene (a partition range
over its frames), selecting only the stale assets and what depends on them; scenes with a run
in flight are left to it, and at most `max_scenes_per_tick` are requested.
"""

from __future__ import annotations

import time
from typing import Any

import dagster as dg

from assets.partitions import AssetJob
from assets.run_order import FRAMES_JOB, step_request
from assets.staleness import downstream_closure, scene_of_run, stale_scenes

IN_FLIGHT = [dg.DagsterRunStatus.QUEUED, dg.DagsterRunStatus.NOT_STARTED, dg.DagsterRunStatus.STARTING,
             dg.DagsterRunStatus.STARTED]
RELABEL_TAG = "cm3d/relabel"


def _frames_per_scene(instance: dg.DagsterInstance, resources: dict[str, Any]) -> tuple[dict[str, int], list[str]]:
    """Keyframes of every registered scene with a stored scene_manifest, and the scenes without one."""
    store = resources["label_store"].store
    counts, unknown = {}, []
    for scene in instance.get_dynamic_partitions("scene"):
        if store.find("scene_manifest", scene) is None:
            unknown.append(scene)
        else:
            counts[scene] = int(store.read("scene_manifest", scene)["num_keyframes"])
    return counts, unknown


def build_relabel_schedule(frames_job: AssetJob, frame_assets: list[dg.AssetsDefinition],
                           resources: dict[str, Any], *, cron: str = "0 2 * * *", max_scenes_per_tick: int = 20,
                           default_status: dg.DefaultScheduleStatus = dg.DefaultScheduleStatus.STOPPED) -> dg.ScheduleDefinition:
    """The relabel schedule over `frame_assets`, judging staleness against `resources` (the code location's)."""

    @dg.schedule(name="relabel_schedule", cron_schedule=cron, job=frames_job, default_status=default_status,
                 description=f"Re-label the scenes with missing or stale per-frame labels (at most {max_scenes_per_tick} per tick).")
    def relabel_schedule(context: dg.ScheduleEvaluationContext):
        instance = context.instance
        counts, unknown = _frames_per_scene(instance, resources)
        busy = {scene_of_run(r) for r in instance.get_runs(filters=dg.RunsFilter(job_name=frames_job.name, statuses=IN_FLIGHT))}
        stale = [s for s in stale_scenes(instance, frame_assets, resources, counts) if s.scene not in busy]
        if not stale:
            note = f" ({len(unknown)} scenes have no scene_manifest yet: the log sensor ingests them)" if unknown else ""
            return dg.SkipReason(f"no stale scenes among {len(counts)}{note}")
        tick = f"{time.time():.0f}"
        requests = []
        for item in stale[:max_scenes_per_tick]:
            context.log.info(f"relabel {item.scene}: {item.summary()}")
            requests.append(step_request(
                FRAMES_JOB, item.scene, counts[item.scene],
                run_key=f"relabel:{item.scene}:{tick}",  # unique per tick: a failed run is retried at the next one
                tags={RELABEL_TAG: item.scene}, asset_selection=downstream_closure(frame_assets, item.assets)))
        if len(stale) > max_scenes_per_tick:
            context.log.info(f"{len(stale) - max_scenes_per_tick} more stale scenes wait for the next tick")
        return requests

    return relabel_schedule


def build_training_schedule(training_job: Any, *, cron: str = "0 4 * * 0",
                            default_status: dg.DefaultScheduleStatus = dg.DefaultScheduleStatus.STOPPED) -> dg.ScheduleDefinition:
    """Weekly: start the training chain (training_job; training_chain_sensor runs the other stages),
    unless a chain run is already in flight."""

    @dg.schedule(name="training_schedule", cron_schedule=cron, job=training_job, default_status=default_status,
                 description="Weekly: pre-train, fine-tune per budget, self-train and evaluate (the training chain).")
    def training_schedule(context: dg.ScheduleEvaluationContext):
        running = context.instance.get_runs(filters=dg.RunsFilter(job_name=training_job.name, statuses=IN_FLIGHT), limit=1)
        if running:
            return dg.SkipReason(f"training_job run {running[0].run_id} is still in flight")
        return dg.RunRequest()

    return training_schedule
