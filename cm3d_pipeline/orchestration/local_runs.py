"""Run the labeling DAG for given scenes in this process, through Dagster (demo, ablation, tests).

It does what the sensors do on a deployment, in the order of assets.run_order: register the
scene and frame partitions, then per scene one ingest run, one run over all its frames and one
rollup run, and finally one summary run over all scenes.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import dagster as dg

from assets.checks import ASSET_CHECKS
from assets.partitions import register_scene_partitions
from assets.run_order import ROLLUP_JOB, SUMMARY_JOB, scene_requests
from assets.training import stage_run_requests
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.orchestration import definitions as d
from cm3d_pipeline.orchestration.bookkeeping import cheap_bookkeeping, partitions_fixed_for_run, pooled_connections
from cm3d_pipeline.orchestration.quiet import prepare_instance_home
from cm3d_pipeline.scenes import discover_logs
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.storage import as_path
from resources.labeling import LabelingSettings

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SceneRunResult:
    """What one scene's runs did."""

    scene: str
    num_frames: int
    run_ids: tuple[str, ...]
    seconds: float
    error: str | None = None  # why the scene failed (keep_going), one line


def failure_message(exc: BaseException) -> str:
    """One line saying why a stage failed: the stage's own error, not Dagster's wrapper."""
    inner = getattr(exc, "user_exception", None) or exc.__cause__ or exc
    return " ".join(str(inner).split()) or type(inner).__name__


def quiet_run_config(log_level: str) -> dict[str, Any]:
    """Run config setting the level of Dagster's console logger."""
    return {"loggers": {"console": {"config": {"log_level": log_level}}}}


EPHEMERAL_JOB = "__ephemeral_asset_job__"  # the job name dagster.materialize gives its runs (kept: runs look the same)


def build_job(selection: Any, resources: dict[str, object]) -> dg.JobDefinition:
    """The job of `selection` (assets, or an AssetSelection) among the code location's assets and
    checks, validated as dagster.materialize validates it."""
    defs = dg.Definitions(jobs=[dg.define_asset_job(name=EPHEMERAL_JOB, selection=selection)],
                          assets=[*d.ALL_ASSETS, *ASSET_CHECKS], resources=resources)
    defs.resolve_all_job_defs()  # validates the graph and resources, as dagster.materialize does
    return defs.resolve_job_def(EPHEMERAL_JOB)


class LocalRunner:
    """In-process runs of selections of the code location's assets and checks on one instance with
    one resource dict, each as `dagster.materialize` runs it; a selection's job is built once
    (definitions, job and snapshot id cost ~30 ms per run when built again)."""

    def __init__(self, instance: dg.DagsterInstance, resources: dict[str, object]) -> None:
        self.instance, self.resources = instance, resources
        self.jobs: dict[tuple, dg.JobDefinition] = {}

    def job(self, selection: list) -> dg.JobDefinition:
        key = tuple(getattr(item, "key", item) for item in selection)
        if key not in self.jobs:
            self.jobs[key] = build_job(selection, self.resources)
        return self.jobs[key]

    def materialize(self, selection: list, **kwargs: Any) -> dg.ExecuteInProcessResult:
        """One run of `selection` (kwargs: partition_key, tags, run_config)."""
        cheap_bookkeeping()
        pooled_connections(self.instance)
        job = self.job(selection)
        with partitions_fixed_for_run(self.instance):
            return job.execute_in_process(instance=self.instance, **kwargs)


def materialize_selection(instance: dg.DagsterInstance, selection: list, resources: dict[str, object],
                          **kwargs: Any) -> dg.ExecuteInProcessResult:
    """One in-process run of `selection` among the code location's assets and checks, as the job of
    that selection runs it (kwargs: partition_key, tags, run_config)."""
    return LocalRunner(instance, resources).materialize(selection, **kwargs)


def run_scenes(
    instance: dg.DagsterInstance,
    log_dir: str | Path,
    label_root: str | Path,
    scenes: list[str] | None = None,
    *,
    resources: dict[str, object] | None = None,
    labeling_overrides: dict[str, Any] | None = None,
    export_dir: str | Path | None = None,
    log_level: str = "INFO",
    keep_going: bool = False,
) -> list[SceneRunResult]:
    """Materialize every stage for the given scenes (default: all logs in `log_dir`).

    Args:
        resources: resource overrides (e.g. {"detector": Detector2D(backend="oracle")}) on top of
            the code location's, whose paths are set to log_dir and label_root.
        labeling_overrides: dotted LabelingConfig overrides for the 3D stages, e.g. {"nms.enabled": False}
            (the `labeling` resource of these runs).
        export_dir: where scene_export writes (default: `exports` beside `label_root`).
        log_level: level of Dagster's console logger for these runs ("DEBUG" shows every event).
        keep_going: a scene whose log cannot be read or whose run fails gets a result with its
            `error` and the next scene goes on; the summary run is then left out (it needs every
            registered scene).

    Raises:
        dagster.DagsterExecutionStepExecutionError (wrapping the stage's error) when a stage fails
        and not `keep_going`; SensorLogError for an unreadable log, likewise.
    """
    found = discover_logs(log_dir)
    chosen = scenes if scenes is not None else sorted(found)
    counts, results = {}, []
    for scene in chosen:
        try:
            with SceneLog(found[scene].path) as log:
                counts[scene] = log.num_keyframes
        except Cm3dError as exc:
            if not keep_going:
                raise
            logger.error("scene %s: not labeled: %s", scene, exc)
            results.append(SceneRunResult(scene, 0, (), 0.0, error=str(exc)))
    register_scene_partitions(instance, counts)
    res = {**d.build_resources(log_dir=str(log_dir), label_root=str(label_root)), **(resources or {})}
    if labeling_overrides:
        res["labeling"] = LabelingSettings.from_overrides(labeling_overrides)
    quiet = quiet_run_config(log_level)
    exports = as_path(export_dir) if export_dir is not None else as_path(label_root).parent / "exports"
    rollup_config = {**quiet, "ops": {"scene_export": {"config": {"export_dir": str(exports)}}}}

    materialize = LocalRunner(instance, res).materialize

    for scene in counts:
        start = time.perf_counter()
        logger.info("scene %s: %d keyframes", scene, counts[scene])
        run_ids: list[str] = []
        error = None
        try:
            for request in scene_requests(scene, counts[scene]):  # the order the sensors launch them in
                config = rollup_config if request.job_name == ROLLUP_JOB else quiet
                run_ids.append(materialize(d.STEP_ASSETS[request.job_name], partition_key=request.partition_key,
                                           tags=request.tags, run_config=config).run_id)
        except Exception as exc:  # a stage's error, wrapped by Dagster
            if not keep_going:
                raise
            error = failure_message(exc)
            logger.error("scene %s: not labeled: %s", scene, error)
        results.append(SceneRunResult(scene, counts[scene], tuple(run_ids), time.perf_counter() - start, error=error))
    if not any(r.error for r in results):
        materialize(d.STEP_ASSETS[SUMMARY_JOB], run_config=quiet)
    return sorted(results, key=lambda r: chosen.index(r.scene))


@dataclass(frozen=True)
class StageRunResult:
    """One training-chain run."""

    job_name: str
    partition: str | None
    run_id: str
    seconds: float


def run_training_chain(
    instance: dg.DagsterInstance,
    log_dir: str | Path,
    label_root: str | Path,
    graph: Any = None,
    *,
    resources: dict[str, object] | None = None,
    op_config: dict[str, dict[str, Any]] | None = None,
    log_level: str = "INFO",
    skip_materialized: bool = False,
    on_run: Callable[[StageRunResult], None] | None = None,
) -> list[StageRunResult]:
    """Materialize the training chain in order, as training_chain_sensor launches it on a deployment.

    Args:
        graph: an assets.training.TrainingGraph (default: the code location's); a camera model's graph
            reads the CenterPoint graph's assets, which must be materialized first.
        op_config: per asset name, its run config (e.g. {"pretrained_detector": {"epochs": 5}}).
        resources: overrides on top of the code location's, whose paths are set to log_dir and label_root.
        skip_materialized: resume a chain that was stopped: skip each run whose assets already have a
            materialization for all its partitions (a stopped training run resumes from its checkpoint).
        on_run: called after each run (e.g. to record progress).

    Raises:
        dagster.DagsterExecutionStepExecutionError (wrapping the stage's error) when a stage fails.
    """
    graph = graph or d.TRAINING
    res = {**d.build_resources(log_dir=str(log_dir), label_root=str(label_root)), **(resources or {})}
    everything = d.LABELING_ASSETS + graph.upstream + graph.assets  # upstream: a camera model's CenterPoint assets
    cheap_bookkeeping()
    pooled_connections(instance)
    chain = f"local-{int(time.time())}"
    results = []
    for stage in graph.stages:
        names = [a.key.path[-1] for a in stage.assets]
        config: dict[str, Any] = quiet_run_config(log_level)
        ops = {n: {"config": op_config[n]} for n in names if op_config and n in op_config}
        if ops:
            config["ops"] = ops
        for request in stage_run_requests(stage, graph, instance, chain):  # the runs the chain sensor would request
            partition = request.partition_key
            if skip_materialized and all(_materialized(instance, a, partition) for a in stage.assets):
                logger.info("training chain: %s%s is materialized, skipped", stage.job_name, f" [{partition}]" if partition else "")
                continue
            start = time.perf_counter()
            logger.info("training chain: %s%s", stage.job_name, f" [{partition}]" if partition else "")
            result = dg.materialize(everything, selection=list(stage.assets), instance=instance, resources=res, run_config=config,
                                    partition_key=partition, tags={**request.tags, "cm3d/stage": stage.job_name})
            results.append(StageRunResult(stage.job_name, partition, result.run_id, time.perf_counter() - start))
            if on_run is not None:
                on_run(results[-1])
    return results


def _materialized(instance: dg.DagsterInstance, asset: dg.AssetsDefinition, partition: str | None) -> bool:
    """Whether `asset` has a materialization for `partition`, or for every partition it has (partition None)."""
    key = asset.key
    if asset.partitions_def is None:
        return instance.get_latest_materialization_event(key) is not None
    done = instance.get_materialized_partitions(key)
    if partition is not None:
        return partition in done
    return set(asset.partitions_def.get_partition_keys(dynamic_partitions_store=instance)) <= done


def ablation_instance(out_dir: str | Path) -> dg.DagsterInstance:
    """The ablation rows' own Dagster instance, `<out>/dagster` (created when missing)."""
    return dg.DagsterInstance.from_config(str(prepare_instance_home(Path(out_dir) / "dagster")))
