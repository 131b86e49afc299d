"""One self-training round's assets: the teacher's detections, the merged labels, the student.

Round r's teacher is round r-1's student (round 1's: the fine-tuned model of the self-training
budget); the rule that merges its detections with the pseudo-labels is
cm3d_pipeline.training.self_training. Built by assets/training.build_training_graph.
"""

import dagster as dg
import pyarrow as pa

from assets._frames import frames_by_scene
from assets.partitions import FRAME_BACKFILL, FRAMES, SCENE_OF_FRAME
from assets.placement import GPU_OP_TAGS, GPU_POOL
from assets.training_config import ALL, GROUP, ModelRunConfig, SelfTrainingRunConfig, model_output, round_name
from cm3d_pipeline.training.frames import FrameRef
from cm3d_pipeline.training.split import TrainingSplit
from cm3d_pipeline.training.stages import GROUND_TRUTH, PSEUDO_LABELS, self_training_frame, teacher_predictions, train_stage
from resources.label_store import LabelStoreRoot
from resources.sensor_logs import SensorLogStore
from resources.training import DetectorTraining


def self_training_round(r: int, teacher: tuple[str, bool], budget: str, prefix: str = "") -> tuple[dg.AssetsDefinition, ...]:
    """detector_predictions, self_training_labels, self_trained_detector of round r (suffixed from round 2; names prefixed
    for a camera model's graph)."""
    preds_name, labels_name = prefix + round_name("detector_predictions", r), prefix + round_name("self_training_labels", r)
    model_name = prefix + round_name("self_trained_detector", r)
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

    # code version 2: the student starts from its teacher (it started from pretrained_detector): bench/study_self_training.py
    @dg.asset(name=model_name, ins={"training_split": dg.AssetIn(), "teacher": dg.AssetIn(key=teacher_name, partition_mapping=mapping)},
              deps=[dg.AssetDep(labels_name, partition_mapping=ALL)], code_version="2", group_name=GROUP, pool=GPU_POOL, op_tags=GPU_OP_TAGS)
    def model(context: dg.AssetExecutionContext, config: ModelRunConfig, training_split: dict, teacher: dict,
              sensor_logs: SensorLogStore, label_store: LabelStoreRoot, detector_training: DetectorTraining) -> dg.Output:
        split = TrainingSplit.from_dict(training_split)
        init = teacher[budget] if teacher_partitioned else teacher
        kind = init.get("model", "centerpoint")
        record = train_stage(model_name, None, detector_training.config(**config.overrides(False)), log_dir=sensor_logs.directory,
                             label_root=label_store.path, targets=labels_name, frames=split.train_frames,
                             init=init, device=detector_training.device, nproc=detector_training.nproc,
                             model=kind, camera=detector_training.camera(kind))
        return model_output(record)

    model.__doc__ = f"Round {r}: initialised from its teacher {teacher_name}, trained on {labels_name} of every train frame."
    return predictions, labels, model
