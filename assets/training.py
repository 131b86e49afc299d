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
from typing import Any, Sequence

import dagster as dg

from assets.partitions import FRAME_KEYS, SCENES
from assets.placement import GPU_OP_TAGS, GPU_POOL
from assets.self_training import self_training_round
from assets.training_config import (
    ALL, GROUP, DetectorEvalRunConfig, ModelRunConfig, SplitRunConfig, model_output, round_name,
)
from assets.training_recipes import Recipes, RecipeModel, recipe_assets
from cm3d_pipeline.training import report
from cm3d_pipeline.training.camera_config import CAMERA_MODELS, MODEL_KINDS
from cm3d_pipeline.training.split import DEFAULT_BUDGETS_PCT, SplitConfig, TrainingSplit, budget_name, budget_pct
from cm3d_pipeline.training.stages import GROUND_TRUTH, PSEUDO_LABELS, evaluation_rows, split_scenes, train_stage
from resources.label_store import LabelStoreRoot
from resources.sensor_logs import SensorLogStore
from resources.training import DetectorTraining

CHAIN_TAG = "cm3d/training_chain"
DEFAULT_BUDGETS = tuple(budget_name(p) for p in DEFAULT_BUDGETS_PCT)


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


def build_training_graph(budgets: tuple[str, ...] = DEFAULT_BUDGETS, rounds: int = 1,
                         self_training_budget: str | None = None, *, model: str = "centerpoint",
                         lidar: TrainingGraph | None = None, recipes: Recipes = Recipes()) -> TrainingGraph:
    """The training assets of one model kind for these label budgets ("5pct", ...) and self-training rounds.

    CenterPoint's graph owns training_split and the contract names. Another kind's graph
    (`model="bevfusion"` or `"bevfusion-c"`) needs the CenterPoint graph as `lidar`: its assets are
    siblings with prefixed names (`model_prefix`), read `lidar`'s training_split, and BEVFusion's
    pre-training starts from `lidar`'s pretrained_detector (the LiDAR branch); BEVFusion-C's from
    random weights. Its budgets must be among `lidar`'s (the split labels those). `recipes` adds the
    study's variants at the self-training budget (assets/training_recipes.py: longer schedules, and for
    CenterPoint the copy-paste grid), run by `recipe_variants_job` after the fine-tuning.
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
              detector_training: DetectorTraining, *, schedule: int = 1, paste: bool | None = None) -> dict:
        """One model run: the shared settings, the stage's schedule (times `schedule`), copy-paste as the
        stage's default or as `paste` fixes it (never for a camera model)."""
        overrides = config.overrides(paste_default and paste_ok)
        if paste is not None:
            overrides["augment.copy_paste"] = paste and paste_ok
        cfg = detector_training.config(**overrides)
        if schedule > 1:
            cfg = cfg.with_overrides(**{"optim.epochs": cfg.optim.epochs * schedule, "optim.min_steps": cfg.optim.min_steps * schedule})
        return train_stage(asset, partition, cfg, log_dir=sensor_logs.directory, label_root=label_store.path, targets=targets,
                           frames=frames, init=init, device=detector_training.device, nproc=detector_training.nproc, model=model,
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
            return model_output(record)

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
            return model_output(record)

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
            return model_output(record)

        camera_pretrained.__doc__ = f"{model} from random weights, trained on the pseudo-labels of every train frame."
        pretrained = camera_pretrained
        first_stage = (pretrained,)

    budget_asset = dict(partitions_def=parts, deps=[dg.AssetDep(GROUND_TRUTH, partition_mapping=ALL)], code_version="1",
                        group_name=GROUP, pool=GPU_POOL, op_tags=GPU_OP_TAGS, backfill_policy=dg.BackfillPolicy.multi_run(1))

    def train_budget(name: str, context: dg.AssetExecutionContext, config: ModelRunConfig, split_doc: dict, init: dict | None,
                     *resources: Any) -> dg.Output:
        budget = context.partition_key
        record = train(name, budget, config, True, GROUND_TRUTH, TrainingSplit.from_dict(split_doc).labelled[budget], init, *resources)
        return model_output(record, {budget: record})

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
    variants, variant_models = recipe_assets(recipes, st_budget, prefix, train)
    if variants:
        graph.assets += variants
        graph.stages.append(Stage(n("recipe_variants_job"), tuple(variants), "none"))
    teacher: tuple[str, bool] = (n("finetuned_detector"), True)
    for r in range(1, rounds + 1):
        preds, labels, round_model = self_training_round(r, teacher, st_budget, prefix)
        graph.assets += [preds, labels, round_model]
        graph.stages += [Stage(n(round_name("self_training_labels_job", r)), (preds, labels), "frames"),
                         Stage(n(round_name("self_train_job", r)), (round_model,), "none")]
        teacher = (round_model.key.path[-1], False)
    evaluation = _detector_eval(budgets, st_budget, rounds, prefix, variant_models)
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
    "recipe_variants_job": "The study's recipe variants at the self-training budget: longer fine-tuning schedules, copy-paste 2 x 2.",
    "detector_eval_job": "Every model on the validation frames: the label-efficiency table.",
}


def _detector_eval(budgets: tuple[str, ...], st_budget: str, rounds: int, prefix: str = "",
                   variants: Sequence[RecipeModel] = ()) -> dg.AssetsDefinition:
    round_names = [prefix + round_name("self_trained_detector", r) for r in range(1, rounds + 1)]
    pre, fine, scr = prefix + "pretrained_detector", prefix + "finetuned_detector", prefix + "scratch_detector"

    # code version 3: rows carry the recipe (schedule, copy_paste_pretrain, copy_paste_finetune) and the TP errors
    @dg.asset(name=prefix + "detector_eval",
              ins={"training_split": dg.AssetIn(), "pretrained_detector": dg.AssetIn(key=pre),
                   "finetuned_detector": dg.AssetIn(key=fine, partition_mapping=ALL),
                   "scratch_detector": dg.AssetIn(key=scr, partition_mapping=ALL)},
              deps=round_names + [v.asset for v in variants], code_version="3", group_name=GROUP, pool=GPU_POOL,
              op_tags=GPU_OP_TAGS)
    def detector_eval(context: dg.AssetExecutionContext, config: DetectorEvalRunConfig, training_split: dict,
                      pretrained_detector: dict, finetuned_detector: dict, scratch_detector: dict, sensor_logs: SensorLogStore,
                      label_store: LabelStoreRoot, detector_training: DetectorTraining) -> dict:
        """Every model on the validation frames (nuScenes metrics): mAP vs label budget, scratch vs pre-trained vs
        self-trained, and the recipe variants."""
        split = TrainingSplit.from_dict(training_split)
        stored = label_store.store.read  # unpartitioned records of the rounds and variants
        pasted = report.copy_paste_of(pretrained_detector)
        models = []
        for b in budgets:
            models.append(report.EvalModel(f"{scr}[{b}]", budget_pct(b), "scratch", 0, scratch_detector[b]))
            models.append(report.EvalModel(f"{fine}[{b}]", budget_pct(b), "pseudo_pretrained", 0, finetuned_detector[b],
                                           copy_paste_pretrain=pasted))
        for r, name in enumerate(round_names, start=1):
            models.append(report.EvalModel(name, budget_pct(st_budget), "pseudo_pretrained", r, stored(name), copy_paste_pretrain=pasted))
        for v in variants:
            init = pretrained_detector if v.pretrained == pre else stored(v.pretrained)
            models.append(report.EvalModel(v.asset, budget_pct(st_budget), "pseudo_pretrained", 0, stored(v.asset), schedule=v.schedule,
                                           copy_paste_pretrain=report.copy_paste_of(init), variant=v.variant))
        common = {"log_dir": sensor_logs.directory, "label_root": label_store.path, "max_range": config.max_range or None,
                  "device": detector_training.device}
        rows = evaluation_rows(models, split, **common)
        zero = report.EvalModel(pre, 0.0, "pseudo_pretrained", 0, pretrained_detector, copy_paste_pretrain=pasted)
        zero_shot = evaluation_rows([zero], split, **common)[0]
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

    @dg.run_status_sensor(name=graph.name("training_chain_sensor"), run_status=dg.DagsterRunStatus.SUCCESS, monitored_jobs=jobs, request_jobs=jobs[1:],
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

