"""The training DAG: split, pre-train, fine-tune / scratch per label budget, self-training rounds, evaluation.

`build_training_graph(budgets, rounds)` makes the assets (names are contracts), one job per
stage, `training_job` (the first stage, whose success starts the rest through
`training_chain_sensor`) and the ordered stage list that both the sensor and the in-process
runner (`local_runs.run_training_chain`) follow. Assets stay thin: each calls one function of
`cm3d_pipeline.training.stages`. Model assets store their record (checkpoint path and SHA-256,
init, frames, targets digest) and use the checkpoint's SHA-256 as their data version, so a
re-trained teacher marks its predictions stale; model runs share the "gpu" pool.

The model kind is a dimension of the graph, not of the partitions: `build_training_graph(...,
model="bevfusion", lidar=<the CenterPoint graph>)` builds sibling assets with prefixed names
(`bevfusion_pretrained_detector`, ...; `model_prefix`) that read the CenterPoint graph's
training_split; BEVFusion's pre-training is initialised from CenterPoint's pretrained_detector,
an input edge, so the lineage is in the asset graph and in the record's `init` (checkpoint,
SHA-256, asset, kind). The code location holds the CenterPoint graph; `cm3d study --models` builds
the others.
"""

import base64
from dataclasses import dataclass, field
from typing import Any, Optional

import dagster as dg
import pyarrow as pa

from assets._frames import frames_by_scene
from assets.partitions import FRAME_BACKFILL, FRAME_KEYS, FRAMES, SCENE_OF_FRAME, SCENES
from assets.placement import GPU_OP_TAGS, GPU_POOL
from cm3d_pipeline.training import report
from cm3d_pipeline.training.camera_config import CAMERA_MODELS, MODEL_KINDS
from cm3d_pipeline.training.frames import FrameRef
from cm3d_pipeline.training.self_training import DEFAULT_SCORE_THRESHOLD
from cm3d_pipeline.training.split import DEFAULT_BUDGETS_PCT, SplitConfig, TrainingSplit, budget_name, budget_pct
from cm3d_pipeline.training.stages import (
    GROUND_TRUTH, PSEUDO_LABELS, evaluation_rows, self_training_frame, split_scenes, teacher_predictions, train_stage,
)
from resources.label_store import LabelStoreRoot
from resources.sensor_logs import SensorLogStore
from resources.training import DetectorTraining

GROUP = "training"
CHAIN_TAG = "cm3d/training_chain"
DEFAULT_BUDGETS = tuple(budget_name(p) for p in DEFAULT_BUDGETS_PCT)
ALL = dg.AllPartitionMapping()


class SplitRunConfig(dg.Config):
    """How training_split divides the registered scenes (budgets are the partitions of the model assets)."""

    val_fraction: float = 0.2
    val_scenes: list[str] = []
    train_scenes: list[str] = []
    seed: int = 0
    sampling: str = "uniform"


class ModelRunConfig(dg.Config):
    """One model stage's schedule on top of the shared DetectorTraining settings (a field left out keeps it)."""

    epochs: Optional[int] = None
    min_steps: Optional[int] = None
    lr_max: Optional[float] = None
    copy_paste: Optional[bool] = None  # None: the stage's default (off for pseudo-labels, on for ground truth)

    def overrides(self, copy_paste_default: bool) -> dict[str, Any]:
        """The dotted TrainingConfig overrides of this stage (None values keep the shared settings)."""
        paste = copy_paste_default if self.copy_paste is None else self.copy_paste
        return {"optim.epochs": self.epochs, "optim.min_steps": self.min_steps, "optim.lr_max": self.lr_max,
                "augment.copy_paste": paste}


class SelfTrainingRunConfig(dg.Config):
    """The self-training rule's score threshold (teacher detections kept at or above it)."""

    score_threshold: float = DEFAULT_SCORE_THRESHOLD


class DetectorEvalRunConfig(dg.Config):
    """Evaluation range cap in metres on top of the class ranges (0 = class ranges only)."""

    max_range: float = 0.0


@dataclass(frozen=True)
class Stage:
    """One run of the chain: a job over some assets, partitioned by nothing, budget or frame."""

    job_name: str
    assets: tuple[dg.AssetsDefinition, ...]
    partitions: str  # "none", "budgets" (one run per budget), "frames" (one run over every frame)


@dataclass
class TrainingGraph:
    """The training assets of one model kind, their jobs and the order the chain runs them in.

    `upstream` holds the assets the graph reads but does not own: for a camera model, the
    CenterPoint graph's (its training_split, and for BEVFusion the pretrained_detector it starts from).
    """

    budgets: tuple[str, ...]
    rounds: int
    self_training_budget: str
    budget_partitions: dg.StaticPartitionsDefinition
    model: str = "centerpoint"
    assets: list[dg.AssetsDefinition] = field(default_factory=list)
    stages: list[Stage] = field(default_factory=list)
    jobs: dict[str, Any] = field(default_factory=dict)
    upstream: list[dg.AssetsDefinition] = field(default_factory=list)

    @property
    def prefix(self) -> str:
        return model_prefix(self.model)

    def name(self, base: str) -> str:
        """This graph's name of an asset or job ("pretrained_detector" -> "bevfusion_pretrained_detector")."""
        return self.prefix + base

    def next_stage(self, job_name: str) -> Stage | None:
        names = [s.job_name for s in self.stages]
        i = names.index(job_name)
        return self.stages[i + 1] if i + 1 < len(self.stages) else None


def model_prefix(model: str) -> str:
    """The asset-name prefix of a model kind's training assets: "" for CenterPoint (the contract names),
    "bevfusion_" and "bevfusion_c_" for the camera students."""
    if model not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {model!r}; available: {', '.join(MODEL_KINDS)}")
    return "" if model == "centerpoint" else model.replace("-", "_") + "_"


def _model_metadata(record: dict[str, Any]) -> dict[str, Any]:
    init = record["init"] or {}
    meta = {"checkpoint": dg.MetadataValue.path(record["checkpoint"]), "sha256": record["sha256"],
            "model": record.get("model", "centerpoint"), "init_sha256": init.get("sha256", ""),
            "frames": record["num_frames"], "targets": record["targets"]["asset"], "targets_sha256": record["targets"]["sha256"],
            "epochs": record["epochs"], "final_loss": float(record["final_loss"] or 0.0), "seconds": float(record["seconds"])}
    if init:  # lineage: which checkpoint (of which asset and kind) this model started from
        meta["init_checkpoint"] = dg.MetadataValue.path(init["checkpoint"])
        meta["init_asset"] = init.get("asset", "") + (f"[{init['partition']}]" if init.get("partition") else "")
        meta["init_model"] = init.get("model", "")
    return meta


def _round_name(base: str, r: int) -> str:
    return base if r == 1 else f"{base}_round_{r}"


def build_training_graph(budgets: tuple[str, ...] = DEFAULT_BUDGETS, rounds: int = 1,
                         self_training_budget: str | None = None, *, model: str = "centerpoint",
                         lidar: TrainingGraph | None = None) -> TrainingGraph:
    """The training assets of one model kind for these label budgets ("5pct", ...) and self-training rounds.

    CenterPoint's graph owns training_split and the contract names. Another kind's graph
    (`model="bevfusion"` or `"bevfusion-c"`) needs the CenterPoint graph as `lidar`: its assets are
    siblings with prefixed names (`model_prefix`), read `lidar`'s training_split, and BEVFusion's
    pre-training starts from `lidar`'s pretrained_detector (the LiDAR branch); BEVFusion-C's from
    random weights. Its budgets must be among `lidar`'s (the split labels those).
    """
    if not budgets:
        raise ValueError("at least one label budget is needed")
    pcts = [budget_pct(b) for b in budgets]  # validates the names
    budgets = tuple(b for _, b in sorted(zip(pcts, budgets)))
    st_budget = self_training_budget or budgets[0]
    if st_budget not in budgets:
        raise ValueError(f"self-training budget {st_budget!r} is not one of {budgets}")
    prefix = model_prefix(model)
    if model != "centerpoint":
        if lidar is None or lidar.model != "centerpoint":
            raise ValueError(f"a {model} training graph needs the centerpoint graph (lidar=...): it reads its training_split")
        if not set(budgets) <= set(lidar.budgets):
            raise ValueError(f"{model} budgets {budgets} are not among the centerpoint graph's {lidar.budgets}")
    parts = dg.StaticPartitionsDefinition(list(budgets))
    graph = TrainingGraph(budgets, rounds, st_budget, parts, model=model, upstream=list(lidar.assets) if prefix and lidar else [])
    n = graph.name
    paste_ok = model not in CAMERA_MODELS  # camera models train without copy-paste (pasted objects have no pixels)

    def train(asset: str, partition: str | None, config: ModelRunConfig, paste_default: bool, targets: str,
              frames: Any, init: dict | None, sensor_logs: SensorLogStore, label_store: LabelStoreRoot,
              detector_training: DetectorTraining) -> dict:
        return train_stage(asset, partition, detector_training.config(**config.overrides(paste_default and paste_ok)),
                           log_dir=sensor_logs.directory, label_root=label_store.path, targets=targets, frames=frames, init=init,
                           device=detector_training.device, nproc=detector_training.nproc, model=model,
                           camera=detector_training.camera(model))

    if not prefix:
        @dg.asset(ins={"scene_manifest": dg.AssetIn(partition_mapping=ALL)}, code_version="1", group_name=GROUP)
        def training_split(context: dg.AssetExecutionContext, config: SplitRunConfig, scene_manifest: dict[str, dict]) -> dict:
            """Train/val scenes and each budget's labelled train frames (seeded; see docs/training.md)."""
            split = split_scenes(scene_manifest, SplitConfig(config.val_fraction, tuple(config.val_scenes), tuple(config.train_scenes),
                                                             config.seed, tuple(pcts), config.sampling))  # type: ignore[arg-type]
            doc = split.to_dict()
            context.add_output_metadata({"seed": split.seed, "train_scenes": len(split.train_scenes), "val_scenes": ", ".join(split.val_scenes),
                                         "frames": dg.MetadataValue.json(doc["counts"])})
            return doc

        @dg.asset(ins={"training_split": dg.AssetIn()}, deps=[dg.AssetDep(PSEUDO_LABELS, partition_mapping=ALL)],
                  code_version="1", group_name=GROUP, pool=GPU_POOL, op_tags=GPU_OP_TAGS)
        def pretrained_detector(context: dg.AssetExecutionContext, config: ModelRunConfig, training_split: dict,
                                sensor_logs: SensorLogStore, label_store: LabelStoreRoot, detector_training: DetectorTraining) -> dg.Output:
            """CenterPoint trained on the pseudo-labels of every train frame (no copy-paste)."""
            split = TrainingSplit.from_dict(training_split)
            record = train("pretrained_detector", None, config, False, PSEUDO_LABELS, split.train_frames, None, sensor_logs,
                           label_store, detector_training)
            return dg.Output(record, data_version=dg.DataVersion(record["sha256"]), metadata=_model_metadata(record))

        pretrained = pretrained_detector
        first_stage: tuple[dg.AssetsDefinition, ...] = (training_split, pretrained)
    elif model == "bevfusion":
        @dg.asset(name=n("pretrained_detector"), ins={"training_split": dg.AssetIn(), "lidar": dg.AssetIn(key="pretrained_detector")},
                  deps=[dg.AssetDep(PSEUDO_LABELS, partition_mapping=ALL)], code_version="1", group_name=GROUP, pool=GPU_POOL,
                  op_tags=GPU_OP_TAGS)
        def fusion_pretrained(context: dg.AssetExecutionContext, config: ModelRunConfig, training_split: dict, lidar: dict,
                              sensor_logs: SensorLogStore, label_store: LabelStoreRoot, detector_training: DetectorTraining) -> dg.Output:
            """BEVFusion initialised from CenterPoint's pretrained_detector (the LiDAR branch), trained on the pseudo-labels of every train frame."""
            split = TrainingSplit.from_dict(training_split)
            record = train(n("pretrained_detector"), None, config, False, PSEUDO_LABELS, split.train_frames, lidar, sensor_logs,
                           label_store, detector_training)
            return dg.Output(record, data_version=dg.DataVersion(record["sha256"]), metadata=_model_metadata(record))

        pretrained = fusion_pretrained
        first_stage = (pretrained,)
    else:
        @dg.asset(name=n("pretrained_detector"), ins={"training_split": dg.AssetIn()}, deps=[dg.AssetDep(PSEUDO_LABELS, partition_mapping=ALL)],
                  code_version="1", group_name=GROUP, pool=GPU_POOL, op_tags=GPU_OP_TAGS)
        def camera_pretrained(context: dg.AssetExecutionContext, config: ModelRunConfig, training_split: dict,
                              sensor_logs: SensorLogStore, label_store: LabelStoreRoot, detector_training: DetectorTraining) -> dg.Output:
            split = TrainingSplit.from_dict(training_split)
            record = train(n("pretrained_detector"), None, config, False, PSEUDO_LABELS, split.train_frames, None, sensor_logs,
                           label_store, detector_training)
            return dg.Output(record, data_version=dg.DataVersion(record["sha256"]), metadata=_model_metadata(record))

        camera_pretrained.__doc__ = f"{model} from random weights, trained on the pseudo-labels of every train frame."
        pretrained = camera_pretrained
        first_stage = (pretrained,)

    budget_asset = dict(partitions_def=parts, deps=[dg.AssetDep(GROUND_TRUTH, partition_mapping=ALL)], code_version="1",
                        group_name=GROUP, pool=GPU_POOL, op_tags=GPU_OP_TAGS, backfill_policy=dg.BackfillPolicy.multi_run(1))

    def train_budget(name: str, context: dg.AssetExecutionContext, config: ModelRunConfig, split_doc: dict, init: dict | None,
                     *resources: Any) -> dg.Output:
        budget = context.partition_key
        record = train(name, budget, config, True, GROUND_TRUTH, TrainingSplit.from_dict(split_doc).labelled[budget], init, *resources)
        return dg.Output({budget: record}, data_version=dg.DataVersion(record["sha256"]), metadata=_model_metadata(record))

    @dg.asset(name=n("finetuned_detector"), ins={"training_split": dg.AssetIn(), "pretrained": dg.AssetIn(key=n("pretrained_detector"))},
              **budget_asset)
    def finetuned(context: dg.AssetExecutionContext, config: ModelRunConfig, training_split: dict, pretrained: dict,
                  sensor_logs: SensorLogStore, label_store: LabelStoreRoot, detector_training: DetectorTraining) -> dg.Output:
        return train_budget(n("finetuned_detector"), context, config, training_split, pretrained, sensor_logs, label_store,
                            detector_training)

    @dg.asset(name=n("scratch_detector"), ins={"training_split": dg.AssetIn()}, **budget_asset)
    def scratch(context: dg.AssetExecutionContext, config: ModelRunConfig, training_split: dict,
                sensor_logs: SensorLogStore, label_store: LabelStoreRoot, detector_training: DetectorTraining) -> dg.Output:
        return train_budget(n("scratch_detector"), context, config, training_split, None, sensor_logs, label_store, detector_training)

    kind = "CenterPoint" if not prefix else model
    finetuned.__doc__ = (f"{kind} initialised from {n('pretrained_detector')}, trained on the budget's ground-truth frames "
                         f"(copy-paste {'on' if paste_ok else 'off'}).")
    scratch.__doc__ = (f"{kind} from random weights, trained on the budget's ground-truth frames "
                       f"(copy-paste {'on' if paste_ok else 'off'}), same schedule.")
    graph.assets = [*first_stage, finetuned, scratch]
    graph.stages = [Stage(n("training_job"), first_stage, "none"), Stage(n("finetune_job"), (finetuned, scratch), "budgets")]
    teacher: tuple[str, bool] = (n("finetuned_detector"), True)
    for r in range(1, rounds + 1):
        preds, labels, round_model = _self_training_round(r, teacher, st_budget, prefix)
        graph.assets += [preds, labels, round_model]
        graph.stages += [Stage(n(_round_name("self_training_labels_job", r)), (preds, labels), "frames"),
                         Stage(n(_round_name("self_train_job", r)), (round_model,), "none")]
        teacher = (round_model.key.path[-1], False)
    evaluation = _detector_eval(budgets, st_budget, rounds, prefix)
    graph.assets.append(evaluation)
    graph.stages.append(Stage(n("detector_eval_job"), (evaluation,), "none"))
    for stage in graph.stages:
        tags = {"cm3d/stage": stage.job_name}
        base = stage.job_name[len(prefix):].split("_round_")[0]
        graph.jobs[stage.job_name] = dg.define_asset_job(stage.job_name, selection=dg.AssetSelection.assets(*stage.assets), tags=tags,
                                                         description=_JOB_DESCRIPTIONS.get(base, ""))
    graph.jobs[n("pretrain_job")] = dg.define_asset_job(n("pretrain_job"), selection=dg.AssetSelection.assets(*first_stage),
                                                        description=f"{' and '.join(a.key.path[-1] for a in first_stage)} alone (no chain).")
    return graph


_JOB_DESCRIPTIONS = {
    "training_job": "The whole training chain: split and pre-train here; training_chain_sensor then runs fine-tuning, "
                    "self-training and detector_eval in order.",
    "finetune_job": "finetuned_detector and scratch_detector of one label budget (one run per budget).",
    "self_training_labels_job": "The teacher's detections and the self-training labels of every frame, in one run.",
    "self_train_job": "A self-trained detector on ground truth + self-training labels.",
    "detector_eval_job": "Every model on the validation frames: the label-efficiency table.",
}


def _self_training_round(r: int, teacher: tuple[str, bool], budget: str, prefix: str = "") -> tuple[dg.AssetsDefinition, ...]:
    """detector_predictions, self_training_labels, self_trained_detector of round r (suffixed from round 2; names prefixed
    for a camera model's graph)."""
    preds_name, labels_name = prefix + _round_name("detector_predictions", r), prefix + _round_name("self_training_labels", r)
    model_name = prefix + _round_name("self_trained_detector", r)
    pretrained_name = prefix + "pretrained_detector"
    teacher_name, teacher_partitioned = teacher
    mapping = dg.SpecificPartitionsPartitionMapping([budget]) if teacher_partitioned else None

    @dg.asset(name=preds_name, partitions_def=FRAMES, code_version="1", group_name=GROUP, pool=GPU_POOL, op_tags=GPU_OP_TAGS, backfill_policy=FRAME_BACKFILL,
              ins={"scene_manifest": dg.AssetIn(partition_mapping=SCENE_OF_FRAME), "training_split": dg.AssetIn(),
                   "teacher": dg.AssetIn(key=teacher_name, partition_mapping=mapping)})
    def predictions(context: dg.AssetExecutionContext, scene_manifest: dict, training_split: dict, teacher: dict,
                    sensor_logs: SensorLogStore, label_store: LabelStoreRoot, detector_training: DetectorTraining) -> dict[str, pa.Table]:
        split = TrainingSplit.from_dict(training_split)
        record = teacher[budget] if teacher_partitioned else teacher
        keys = {FrameRef(scene, i): key for scene, frames in frames_by_scene(context, scene_manifest).items() for key, i in frames}
        wanted = [ref for ref in keys if split.role(ref, budget) == "unlabelled"]
        tables = teacher_predictions(record, wanted, log_dir=sensor_logs.directory, label_root=label_store.path,
                                     device=detector_training.device)
        context.add_output_metadata({"teacher": teacher_name, "teacher_sha256": record["sha256"], "frames": len(tables),
                                     "boxes": sum(t.num_rows for t in tables.values()), "skipped_labelled_or_val": len(keys) - len(wanted)})
        return {keys[ref]: t for ref, t in tables.items()}

    predictions.__doc__ = f"Round {r}: {teacher_name}'s detections on every train frame the {budget} budget leaves unlabelled."

    @dg.asset(name=labels_name, partitions_def=FRAMES, code_version="1", group_name=GROUP, backfill_policy=FRAME_BACKFILL,
              ins={"scene_manifest": dg.AssetIn(partition_mapping=SCENE_OF_FRAME), "training_split": dg.AssetIn(),
                   "predictions": dg.AssetIn(key=preds_name), "pseudo": dg.AssetIn(key=PSEUDO_LABELS),
                   "gt": dg.AssetIn(key=GROUND_TRUTH)})
    def labels(context: dg.AssetExecutionContext, config: SelfTrainingRunConfig, scene_manifest: dict, training_split: dict,
               predictions: dict, pseudo: dict, gt: dict) -> dict[str, pa.Table]:
        split = TrainingSplit.from_dict(training_split)
        out: dict[str, pa.Table] = {}
        for scene, frames in frames_by_scene(context, scene_manifest).items():
            for key, i in frames:
                ref = FrameRef(scene, i)
                table = self_training_frame(split.role(ref, budget), predictions.get(key), pseudo.get(key), gt.get(key),
                                            where=f"{labels_name} {ref}", score_threshold=config.score_threshold)
                if table is not None:
                    out[key] = table
        context.add_output_metadata({"frames": len(out), "boxes": sum(t.num_rows for t in out.values()),
                                     "score_threshold": config.score_threshold})
        return out

    labels.__doc__ = (f"Round {r}: ground truth on the {budget} budget's frames; elsewhere in train, detections scoring at "
                      "least the threshold plus the pseudo-labels no detection of the same class covers.")

    @dg.asset(name=model_name, ins={"training_split": dg.AssetIn(), "pretrained_detector": dg.AssetIn(key=pretrained_name)},
              deps=[dg.AssetDep(labels_name, partition_mapping=ALL)], code_version="1", group_name=GROUP, pool=GPU_POOL, op_tags=GPU_OP_TAGS)
    def model(context: dg.AssetExecutionContext, config: ModelRunConfig, training_split: dict, pretrained_detector: dict,
              sensor_logs: SensorLogStore, label_store: LabelStoreRoot, detector_training: DetectorTraining) -> dg.Output:
        split = TrainingSplit.from_dict(training_split)
        kind = pretrained_detector.get("model", "centerpoint")
        record = train_stage(model_name, None, detector_training.config(**config.overrides(False)), log_dir=sensor_logs.directory,
                             label_root=label_store.path, targets=labels_name, frames=split.train_frames,
                             init=pretrained_detector, device=detector_training.device, nproc=detector_training.nproc,
                             model=kind, camera=detector_training.camera(kind))
        return dg.Output(record, data_version=dg.DataVersion(record["sha256"]), metadata=_model_metadata(record))

    model.__doc__ = f"Round {r}: initialised from {pretrained_name}, trained on {labels_name} of every train frame."
    return predictions, labels, model


def _detector_eval(budgets: tuple[str, ...], st_budget: str, rounds: int, prefix: str = "") -> dg.AssetsDefinition:
    round_names = [prefix + _round_name("self_trained_detector", r) for r in range(1, rounds + 1)]
    pre, fine, scr = prefix + "pretrained_detector", prefix + "finetuned_detector", prefix + "scratch_detector"

    # code version 2: a row names its asset in `asset` and its kind in `model` (absent: CenterPoint)
    @dg.asset(name=prefix + "detector_eval",
              ins={"training_split": dg.AssetIn(), "pretrained_detector": dg.AssetIn(key=pre),
                   "finetuned_detector": dg.AssetIn(key=fine, partition_mapping=ALL),
                   "scratch_detector": dg.AssetIn(key=scr, partition_mapping=ALL)},
              deps=round_names, code_version="2", group_name=GROUP, pool=GPU_POOL, op_tags=GPU_OP_TAGS)
    def detector_eval(context: dg.AssetExecutionContext, config: DetectorEvalRunConfig, training_split: dict,
                      pretrained_detector: dict, finetuned_detector: dict, scratch_detector: dict, sensor_logs: SensorLogStore,
                      label_store: LabelStoreRoot, detector_training: DetectorTraining) -> dict:
        """Every model on the validation frames (nuScenes metrics): mAP vs label budget, scratch vs pre-trained vs self-trained."""
        split = TrainingSplit.from_dict(training_split)
        models = []
        for b in budgets:
            models.append((f"{scr}[{b}]", budget_pct(b), "scratch", 0, scratch_detector[b]))
            models.append((f"{fine}[{b}]", budget_pct(b), "pseudo_pretrained", 0, finetuned_detector[b]))
        for r, name in enumerate(round_names, start=1):  # unpartitioned records, read from the label store
            models.append((name, budget_pct(st_budget), "pseudo_pretrained", r, label_store.store.read(name)))
        common = {"log_dir": sensor_logs.directory, "label_root": label_store.path, "max_range": config.max_range or None,
                  "device": detector_training.device}
        rows = evaluation_rows(models, split, **common)
        zero_shot = evaluation_rows([(pre, 0.0, "pseudo_pretrained", 0, pretrained_detector)], split, **common)[0]
        png = report.label_efficiency_png(rows)
        context.add_output_metadata({
            "table": dg.MetadataValue.md(report.markdown_table(rows + [zero_shot])),
            "mAP_vs_budget": dg.MetadataValue.md(f"![mAP vs label budget](data:image/png;base64,{base64.b64encode(png).decode()})"),
            "val_frames": len(split.val_frames),
        })
        return {"rows": rows, "zero_shot": zero_shot, "val_frames": len(split.val_frames), "max_range": config.max_range or None}

    return detector_eval


def training_chain_sensor(graph: TrainingGraph) -> dg.SensorDefinition:
    """After each successful run of the chain (started by training_job), launch the next stage."""
    jobs = [graph.jobs[s.job_name] for s in graph.stages]

    @dg.run_status_sensor(name="training_chain_sensor", run_status=dg.DagsterRunStatus.SUCCESS, monitored_jobs=jobs, request_jobs=jobs[1:],
                          default_status=dg.DefaultSensorStatus.RUNNING)
    def training_chain(context: dg.RunStatusSensorContext):
        run = context.dagster_run
        chain = run.run_id if run.job_name == graph.name("training_job") else run.tags.get(CHAIN_TAG)
        if not chain:
            return dg.SkipReason(f"{run.job_name} run {run.run_id} is not part of a training chain")
        stage = graph.next_stage(run.job_name)
        if stage is None:
            return dg.SkipReason(f"training chain {chain} is complete")
        if run.job_name == graph.name("finetune_job"):
            done = context.instance.get_runs(filters=dg.RunsFilter(job_name=graph.name("finetune_job"), tags={CHAIN_TAG: chain},
                                                                    statuses=[dg.DagsterRunStatus.SUCCESS]))
            if len({r.tags.get("dagster/partition") for r in done}) < len(graph.budgets):
                return dg.SkipReason(f"training chain {chain}: {len(done)} of {len(graph.budgets)} budgets fine-tuned")
        return stage_run_requests(stage, graph, context.instance, chain)

    return training_chain


def stage_run_requests(stage: Stage, graph: TrainingGraph, instance: dg.DagsterInstance, chain: str) -> list[dg.RunRequest]:
    """The runs of one stage: one per budget, one over every registered frame, or one."""
    tags = {CHAIN_TAG: chain}
    key = f"{chain}:{stage.job_name}"
    if stage.partitions == "budgets":
        return [dg.RunRequest(job_name=stage.job_name, partition_key=b, tags=tags, run_key=f"{key}:{b}") for b in graph.budgets]
    if stage.partitions == "frames":
        return [dg.RunRequest(job_name=stage.job_name, tags={**tags, **all_frames_range_tags(instance)}, run_key=key)]
    return [dg.RunRequest(job_name=stage.job_name, tags=tags, run_key=key)]


def all_frames_range_tags(instance: dg.DagsterInstance) -> dict[str, str]:
    """Run tags selecting every registered (scene, frame) as one single-run range (the rectangle of the two corners)."""
    scenes, frames = instance.get_dynamic_partitions(SCENES.name), instance.get_dynamic_partitions(FRAME_KEYS.name)
    if not scenes or not frames:
        raise dg.Failure("no scene or frame partitions are registered; run cm3d register or the discovery sensor first")
    first = dg.MultiPartitionKey({"scene": scenes[0], "frame": frames[0]})
    last = dg.MultiPartitionKey({"scene": scenes[-1], "frame": frames[-1]})
    return {"dagster/asset_partition_range_start": str(first), "dagster/asset_partition_range_end": str(last)}

