"""The training DAG's stages as plain functions; each Dagster asset in assets/training.py calls one.

Models live under `<label_root>/_models/<asset>/`: `runs/<partition>/` (checkpoint.pt and
train.json of the run, resumable) and `checkpoints/<sha256>.pt` (every published version,
content-addressed, never overwritten). A model stage returns its record (see runs.train_model).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import pyarrow as pa

from cm3d_pipeline import paths
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.storage import as_path, is_remote
from cm3d_pipeline.training.camera_config import CameraConfig
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.errors import TrainingDataError
from cm3d_pipeline.training.frames import FrameReader, FrameRef
from cm3d_pipeline.training.report import EvalModel, eval_row, evaluate_checkpoint
from cm3d_pipeline.training.self_training import merge_self_training_labels
from cm3d_pipeline.training.split import SplitConfig, TrainingSplit, make_split

logger = logging.getLogger(__name__)

MODELS_DIR = "_models"
PSEUDO_LABELS = "fused_pseudo_labels"
GROUND_TRUTH = "ground_truth_boxes"


def model_dirs(label_root: str | Path, asset: str, partition: str | None) -> tuple[Path, Path]:
    """(run folder, published-checkpoint folder) of a model asset's partition.

    Beside the labels when they are on a local or shared filesystem; under <data root>/_models
    when the label store is an object store (checkpoints are resumed and loaded as local files).
    """
    root = as_path(label_root)
    base = (paths.data_root() if is_remote(root) else root) / MODELS_DIR / asset
    return base / "runs" / (partition or "all"), base / "checkpoints"


def split_scenes(manifests: Mapping[str, Mapping[str, Any]], config: SplitConfig) -> TrainingSplit:
    """The split of every registered scene (scene_manifest values by scene)."""
    return make_split({scene: int(m["num_keyframes"]) for scene, m in manifests.items()}, config)


def train_stage(asset: str, partition: str | None, config: TrainingConfig, *, log_dir: str | Path, label_root: str | Path,
                targets: str, frames: Sequence[FrameRef], init: Mapping[str, Any] | None = None, device: str = "cpu",
                nproc: int = 1, model: str = "centerpoint", camera: CameraConfig | None = None) -> dict[str, Any]:
    """Train one model of the DAG (of kind `model`; `camera` for the camera kinds) and return its record
    (with the asset and partition; `init` names the checkpoint, asset and partition it started from)."""
    from cm3d_pipeline.training.runs import train_model  # torch: here, so that the code location loads without it

    run_dir, artifacts = model_dirs(label_root, asset, partition)
    record = train_model(config, log_dir=log_dir, label_root=label_root, targets=targets, frames=frames, run_dir=run_dir,
                         artifact_dir=artifacts, init=dict(init) if init else None, device=device, nproc=nproc,
                         model=model, camera=camera)
    return {"asset": asset, "partition": partition, **record}


def teacher_predictions(teacher: Mapping[str, Any], frames: Sequence[FrameRef], *, log_dir: str | Path,
                        label_root: str | Path, device: str = "cpu") -> dict[FrameRef, pa.Table]:
    """The teacher's detections per frame; `source` records the kind and checkpoint ("centerpoint@<sha256[:12]>")."""
    from cm3d_pipeline.training.predict import load_detector, predict_frames  # torch (see train_stage)

    if not frames:
        return {}
    detector = load_detector(teacher["checkpoint"], device)
    reader = FrameReader(log_dir, detector.config.data, labels=LabelStore(label_root))
    try:
        tables = predict_frames(detector, reader, frames)
    finally:
        reader.close()
    tag = f"{detector.kind}@{teacher['sha256'][:12]}"
    return {ref: t.set_column(t.schema.get_field_index("source"), "source", pa.array([tag] * t.num_rows, pa.string()))
            for ref, t in tables.items()}


def self_training_frame(role: str, predictions: pa.Table | None, pseudo: pa.Table | None, gt: pa.Table | None, *,
                        where: str, score_threshold: float) -> pa.Table | None:
    """A frame's self-training labels: ground truth where labelled, the merge rule where not, None for val frames.

    Raises:
        TrainingDataError: an input the frame's role needs is missing (named by `where`).
    """
    if role == "labelled":
        if gt is None:
            raise TrainingDataError(f"{where}: a labelled frame has no {GROUND_TRUTH}")
        return gt
    if role != "unlabelled":
        return None
    if predictions is None or pseudo is None:
        missing = [n for n, v in (("detector_predictions", predictions), (PSEUDO_LABELS, pseudo)) if v is None]
        raise TrainingDataError(f"{where}: an unlabelled train frame has no {' or '.join(missing)}")
    return merge_self_training_labels(predictions, pseudo, score_threshold=score_threshold)


def evaluation_rows(models: Sequence[EvalModel], split: TrainingSplit, *, log_dir: str | Path, label_root: str | Path,
                    max_range: float | None = None, device: str = "cpu") -> list[dict[str, Any]]:
    """Evaluate models on the split's val frames: one table row each (report.eval_row)."""
    rows = []
    for model in models:
        report = evaluate_checkpoint(model.record["checkpoint"], str(log_dir), str(label_root), list(split.val_frames),
                                     max_range=max_range, device=device)
        rows.append(eval_row(model, report))
        logger.info("%s: val mAP %.3f NDS %.3f", model.asset, rows[-1]["mAP"], rows[-1]["NDS"])
    return rows

