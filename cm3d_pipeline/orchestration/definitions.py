"""The Dagster code location of cm3d: every asset, job, sensor and resource meets here.

`code_location()` builds the Definitions that `cm3d_pipeline.definitions` exposes as `defs`
(what `dagster dev -w workspace.yaml` loads). Paths come from the resources' fields, which
default to $CM3D_LOGS / $CM3D_LABELS (folders or URLs such as s3://bucket/logs), else
$CM3D_HOME/logs and $CM3D_HOME/labels (CM3D_HOME defaults to ~/.cm3d), resolved when a run or
tick uses them. Models default to the offline backends (coco-ssd, grabcut).
A data root may hold `resources.json` (resources/settings_file.py: detector, segmenter, labeling
settings, and the roots `cm3d label` recorded); `cm3d demo` writes one so the code location over a demo uses the demo's models.
Schedules: `relabel_schedule` (on; cron $CM3D_RELABEL_CRON, default nightly 02:00, at most
$CM3D_RELABEL_MAX_SCENES scenes per tick, default 20) and `training_schedule` (off until turned
on; cron $CM3D_TRAINING_CRON, default Sundays 04:00).
Training models: $CM3D_TRAINING_MODELS (comma-separated, default centerpoint; e.g.
centerpoint,bevfusion,bevfusion-c adds each camera student's sibling graph: bevfusion_training_job
and its bevfusion_training_chain_sensor; launch that job once training_split, and for BEVFusion
pretrained_detector, are materialized).
Executor of launched runs: $CM3D_EXECUTOR (build_executor; docs/deploy.md). The discovery and
frames sensors tick every $CM3D_DISCOVERY_INTERVAL_S seconds (default 30).
"""

from __future__ import annotations

import os

from cm3d_pipeline.orchestration.bookkeeping import cheap_bookkeeping
from cm3d_pipeline.orchestration.quiet import quiet_dagster

quiet_dagster()  # before the asset modules import: their beta APIs warn at definition time

import dagster as dg  # noqa: E402

from assets import calibration, detection, evaluation, exports, ground_truth, lifting, scenes  # noqa: E402
from assets.checks import ASSET_CHECKS  # noqa: E402
from assets.discovery import build_scene_frames_sensor, build_scene_log_sensor, build_scene_rollup_sensor, incomplete_timeout_s  # noqa: E402
from assets.run_order import FRAMES_JOB, INGEST_JOB, ROLLUP_JOB, SUMMARY_JOB  # noqa: E402
from assets.schedules import build_relabel_schedule, build_training_schedule  # noqa: E402
from assets.training import TrainingGraph, build_training_graph, training_chain_sensor  # noqa: E402
from cm3d_pipeline.training.camera_config import model_kinds  # noqa: E402
from resources import DetectorTraining, LabelStoreIOManager, LabelStoreRoot, SensorLogStore  # noqa: E402
from resources.labeling import LabelingSettings  # noqa: E402
from resources.models import Detector2D, Segmenter  # noqa: E402
from resources.settings_file import load_resource_settings  # noqa: E402

SCENE_ASSETS = [scenes.scene_manifest]
FRAME_ASSETS = [ground_truth.ground_truth_boxes, detection.camera_detections, detection.camera_masks, *lifting.LIFTING_ASSETS]
ROLLUP_ASSETS = [ground_truth.scene_ground_truth, evaluation.pseudo_label_eval, exports.scene_export]
SUMMARY_ASSETS = [evaluation.pseudo_label_eval_all]
ABLATION_ASSETS = [evaluation.ablation_table]
CALIBRATION_ASSETS = [calibration.fusion_calibration]
LABELING_ASSETS = SCENE_ASSETS + FRAME_ASSETS + ROLLUP_ASSETS + SUMMARY_ASSETS + ABLATION_ASSETS + CALIBRATION_ASSETS
# The training DAG with the default label budgets (5, 10, 20, 100 %) and one self-training round;
# `cm3d study` builds its own with build_training_graph(budgets, rounds).
TRAINING = build_training_graph()
ALL_ASSETS = LABELING_ASSETS + TRAINING.assets

ingest_job = dg.define_asset_job(INGEST_JOB, selection=dg.AssetSelection.assets(*SCENE_ASSETS),
                                 description="Per scene: read the log's summary into scene_manifest.")
frames_job = dg.define_asset_job(FRAMES_JOB, selection=dg.AssetSelection.assets(*FRAME_ASSETS),
                                 description="Per scene: every per-frame stage over all keyframes, in one run.")
rollup_job = dg.define_asset_job(ROLLUP_JOB, selection=dg.AssetSelection.assets(*ROLLUP_ASSETS),
                                 description="Per scene: ground truth, pseudo-label metrics and exports gathered from its frames.")
ablation_job = dg.define_asset_job("ablation_job", selection=dg.AssetSelection.assets(*ABLATION_ASSETS),
                                   description="The refinement ablation table, read from the rows `cm3d ablation` ran.")
summary_job = dg.define_asset_job(SUMMARY_JOB, selection=dg.AssetSelection.assets(*SUMMARY_ASSETS),
                                  description="Pseudo-label metrics over every scene with ground truth.")
# What each step of assets.run_order materializes (the local runs run these selections in order).
STEP_ASSETS = {INGEST_JOB: SCENE_ASSETS, FRAMES_JOB: FRAME_ASSETS, ROLLUP_JOB: ROLLUP_ASSETS, SUMMARY_JOB: SUMMARY_ASSETS}


def build_resources(
    log_dir: str = "", label_root: str = "", detector: Detector2D | None = None, segmenter: Segmenter | None = None,
    training: DetectorTraining | None = None, labeling: LabelingSettings | None = None,
) -> dict[str, object]:
    """The resource dict; empty paths mean the $CM3D_HOME defaults, None models the offline defaults.

    The IO manager holds the label_store resource itself: one root, one owner.
    """
    label_store = LabelStoreRoot(root=label_root)
    return {
        "sensor_logs": SensorLogStore(log_dir=log_dir),
        "io_manager": LabelStoreIOManager(label_store=label_store),
        "label_store": label_store,
        "detector": detector or Detector2D(),
        "segmenter": segmenter or Segmenter(),
        "detector_training": training or DetectorTraining(),
        "labeling": labeling or LabelingSettings(),
    }


EXECUTOR_ENV = "CM3D_EXECUTOR"
MAX_STEPS_ENV = "CM3D_MAX_CONCURRENT_STEPS"


def build_executor(kind: str | None = None) -> dg.ExecutorDefinition:
    """The executor of runs launched from the code location: `kind`, else $CM3D_EXECUTOR, else multiprocess.

    multiprocess: Dagster's multi-or-in-process executor (run config may still choose
      `in_process: {}` or any multiprocess setting), whose multiprocess steps default to processes
      forked from a server that imported the code location once (forkserver preload: no per-step
      import of torch and Dagster; half the wall time of spawn on the labeling DAG) and to at most
      $CM3D_MAX_CONCURRENT_STEPS steps at a time (default: the CPU count).
    in_process: every step in the run's process.
    k8s: dagster-k8s's k8s_job_executor (cm3d[k8s]), one Kubernetes Job per step; namespace,
      image and per-step resources come from the run config (deploy/k8s-run-config.yaml) and the
      model steps' `dagster-k8s/config` tags (assets/placement.py).
    """
    kind = (kind or os.environ.get(EXECUTOR_ENV) or "multiprocess").strip().lower()
    if kind == "multiprocess":
        steps = os.environ.get(MAX_STEPS_ENV, "").strip()
        if steps and not steps.isdigit():
            raise ValueError(f"${MAX_STEPS_ENV}={steps!r} is not a whole number of steps")

        def with_defaults(config: dict) -> dict:
            if "multiprocess" not in config:
                return config
            multiprocess = dict(config["multiprocess"])
            multiprocess.setdefault("start_method", {"forkserver": {"preload_modules": ["cm3d_pipeline.definitions"]}})
            if steps and multiprocess.get("max_concurrent") is None:
                multiprocess["max_concurrent"] = int(steps)
            return {"multiprocess": multiprocess}

        return dg.multi_or_in_process_executor.configured(
            with_defaults, name="cm3d_multiprocess", config_schema=dg.multi_or_in_process_executor.config_schema.as_field())
    if kind == "in_process":
        return dg.in_process_executor
    if kind == "k8s":
        try:
            from dagster_k8s import k8s_job_executor
        except ImportError as exc:
            raise ImportError(f"${EXECUTOR_ENV}=k8s needs dagster-k8s: pip install 'cm3d[k8s]' ({exc})") from exc
        return k8s_job_executor
    raise ValueError(f"${EXECUTOR_ENV}={kind!r}: choose multiprocess, in_process or k8s")


MODELS_ENV = "CM3D_TRAINING_MODELS"


def camera_graphs(training: TrainingGraph, models: str) -> list[TrainingGraph]:
    """The camera students' sibling graphs beside CenterPoint's `training` for a model list
    ("centerpoint,bevfusion"), with the same budgets and rounds (raises ValueError naming the variable)."""
    try:
        kinds = model_kinds(models)
    except ValueError as exc:
        raise ValueError(f"${MODELS_ENV}: {exc}") from None
    return [build_training_graph(training.budgets, rounds=training.rounds, self_training_budget=training.self_training_budget,
                                 model=m, lidar=training) for m in kinds[1:]]


def build_definitions(training: TrainingGraph = TRAINING, resources: dict[str, object] | None = None,
                      models: str | None = None) -> dg.Definitions:
    """The code location: labeling and training assets, their jobs, schedules, sensors and resources.

    `models` (default $CM3D_TRAINING_MODELS, else "centerpoint") adds the camera students' graphs."""
    resources = resources or build_resources()
    graphs = [training] + camera_graphs(training, models if models is not None else os.environ.get(MODELS_ENV, "centerpoint"))
    interval = int(os.environ.get("CM3D_DISCOVERY_INTERVAL_S", "30"))  # how often the sensors list logs / manifests
    schedules = [
        build_relabel_schedule(frames_job, FRAME_ASSETS, resources, cron=os.environ.get("CM3D_RELABEL_CRON", "0 2 * * *"),
                               max_scenes_per_tick=int(os.environ.get("CM3D_RELABEL_MAX_SCENES", "20")),
                               default_status=dg.DefaultScheduleStatus.RUNNING),
        build_training_schedule(training.jobs["training_job"], cron=os.environ.get("CM3D_TRAINING_CRON", "0 4 * * 0")),
    ]
    return dg.Definitions(
        assets=LABELING_ASSETS + [a for g in graphs for a in g.assets],
        jobs=[ingest_job, frames_job, rollup_job, summary_job, ablation_job, *(j for g in graphs for j in g.jobs.values())],
        asset_checks=ASSET_CHECKS,
        schedules=schedules,
        sensors=[
            build_scene_log_sensor(ingest_job, minimum_interval_seconds=interval, incomplete_timeout_s=incomplete_timeout_s()),
            build_scene_frames_sensor(frames_job, minimum_interval_seconds=interval),
            build_scene_rollup_sensor(frames_job, rollup_job),
            *(training_chain_sensor(g) for g in graphs),
        ],
        resources=resources,
        executor=build_executor(),
    )


def code_location() -> dg.Definitions:
    """The code location as Dagster loads it: the models and labeling settings of
    $CM3D_HOME/resources.json when it exists (cm3d demo writes one), read now, not at import; and
    Dagster's bookkeeping switches for the runs its process starts (orchestration.bookkeeping)."""
    cheap_bookkeeping()
    return build_definitions(resources=build_resources(**load_resource_settings()))
