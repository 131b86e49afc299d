"""The labeling DAG's run order, written once: per scene ingest -> frames -> rollup, then a summary.

Every launcher builds its runs here: the discovery sensors and the relabel schedule (each asks for
one step when the step before it has finished), the local runs (`cm3d label`, `demo`, `study`,
`ablation`: every step in order, in this process) and `cm3d materialize` (a selection, split into
its scene-level and per-frame parts). The training chain's order is `TrainingGraph.stages` with
`stage_run_requests` (assets/training.py), used by its sensor and by the local runs alike.
"""

from __future__ import annotations

from typing import Any

import dagster as dg

from assets.partitions import scene_frame_range_tags

INGEST_JOB = "ingest_job"  # per scene: scene_manifest
FRAMES_JOB = "frames_job"  # per scene: every per-frame stage over all its keyframes, in one run
ROLLUP_JOB = "scene_rollup_job"  # per scene: ground truth, metrics and exports gathered from its frames
SUMMARY_JOB = "summary_job"  # once: metrics over every scene
SCENE_STEPS = (INGEST_JOB, FRAMES_JOB, ROLLUP_JOB)


def scene_target(scene: str) -> dict[str, Any]:
    """How a run addresses one scene's scene-level partition (dg.materialize / RunRequest keywords)."""
    return {"partition_key": scene}


def frames_target(scene: str, num_frames: int) -> dict[str, Any]:
    """How a run addresses all frames of one scene: a single-run partition range, as tags."""
    return {"tags": scene_frame_range_tags(scene, num_frames)}


def step_target(job_name: str, scene: str | None = None, num_frames: int = 0) -> dict[str, Any]:
    """The partition keywords of one step of the order for `scene` (none for the summary)."""
    if job_name == FRAMES_JOB:
        return frames_target(scene or "", num_frames)
    if job_name in (INGEST_JOB, ROLLUP_JOB):
        return scene_target(scene or "")
    return {}


def step_request(job_name: str, scene: str | None = None, num_frames: int = 0, *, run_key: str | None = None,
                 tags: dict[str, str] | None = None, asset_selection: list[dg.AssetKey] | None = None) -> dg.RunRequest:
    """The run request of one step for `scene`; `tags` are added to the step's own."""
    target = step_target(job_name, scene, num_frames)
    return dg.RunRequest(job_name=job_name, run_key=run_key, partition_key=target.get("partition_key"),
                         tags={**target.get("tags", {}), **(tags or {})}, asset_selection=asset_selection)


def scene_requests(scene: str, num_frames: int) -> list[dg.RunRequest]:
    """Every step of one scene, in order (the local runs take them one after the other)."""
    return [step_request(job, scene, num_frames) for job in SCENE_STEPS]
