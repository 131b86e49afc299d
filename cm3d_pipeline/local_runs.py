"""Run the labeling DAG for given scenes in this process, through Dagster (demo, tests, CLI).

It does what the sensors do on a deployment, in order: register the scene and frame
partitions, then per scene one ingest run, one run over all its frames, one rollup run.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import dagster as dg

from cm3d_pipeline.scenes import discover_logs
from cm3d_pipeline.sensors.reader import SceneLog

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SceneRunResult:
    """What one scene's runs did."""

    scene: str
    num_frames: int
    run_ids: tuple[str, ...]
    seconds: float


def run_scenes(
    instance: dg.DagsterInstance,
    log_dir: str | Path,
    label_root: str | Path,
    scenes: list[str] | None = None,
    *,
    log_level: str = "INFO",
) -> list[SceneRunResult]:
    """Materialize every stage for the given scenes (default: all logs in `log_dir`).

    Raises:
        dagster.DagsterExecutionStepExecutionError (wrapping the stage's error) when a stage fails.

    Args:
        log_level: level of Dagster's console logger for these runs ("DEBUG" shows every event).
    """
    import time

    from assets.partitions import register_scene_partitions, scene_frame_range_tags
    from cm3d_pipeline import definitions as d

    found = discover_logs(log_dir)
    chosen = scenes if scenes is not None else sorted(found)
    counts = {}
    for scene in chosen:
        with SceneLog(found[scene].path) as log:
            counts[scene] = log.num_keyframes
    register_scene_partitions(instance, counts)
    resources = d.build_resources(log_dir=str(log_dir), label_root=str(label_root))
    quiet = {"loggers": {"console": {"config": {"log_level": log_level}}}}
    results = []
    for scene in chosen:
        start = time.perf_counter()
        logger.info("scene %s: %d keyframes", scene, counts[scene])
        runs = [
            dg.materialize(d.SCENE_ASSETS, instance=instance, resources=resources, partition_key=scene, run_config=quiet),
            dg.materialize(d.FRAME_ASSETS + d.SCENE_ASSETS, selection=d.FRAME_ASSETS, instance=instance, resources=resources,
                           tags=scene_frame_range_tags(scene, counts[scene]), run_config=quiet),
            dg.materialize(d.ROLLUP_ASSETS + d.FRAME_ASSETS + d.SCENE_ASSETS, selection=d.ROLLUP_ASSETS, instance=instance,
                           resources=resources, partition_key=scene, run_config=quiet),
        ]
        results.append(SceneRunResult(scene, counts[scene], tuple(r.run_id for r in runs), time.perf_counter() - start))
    return results
