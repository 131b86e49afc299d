"""Training a model as a pipeline stage: validate, train (in-process or under torchrun), publish.

`train_model` is what every model asset calls. It validates the training set first (so bad
input fails before any training), trains into a run folder (resuming that run after a crash,
starting over when the folder holds another run), then copies the final checkpoint to a
content-addressed file `<artifacts>/<sha256>.pt` that is never overwritten, and returns a
record of what was trained on what: the lineage a model asset stores.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any, Sequence

from cm3d_pipeline.atomic import atomic_write
from cm3d_pipeline.training.camera_config import CAMERA_MODELS, CameraConfig
from cm3d_pipeline.training.checkpoint import file_sha256
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.distributed import train_under_torchrun
from cm3d_pipeline.training.errors import TrainingDataError
from cm3d_pipeline.training.frames import FrameRef
from cm3d_pipeline.training.split import frames_to_json
from cm3d_pipeline.training.trainer import CHECKPOINT_NAME, SUMMARY_NAME, check_camera_training, existing_run, train_detector
from cm3d_pipeline.training.training_set import build_training_set

logger = logging.getLogger(__name__)


def train_model(
    config: TrainingConfig, *, log_dir: str | Path, label_root: str | Path, targets: str, frames: Sequence[FrameRef],
    run_dir: str | Path, artifact_dir: str | Path, init: dict[str, Any] | None = None, device: str = "cpu",
    nproc: int = 1, model: str = "centerpoint", camera: CameraConfig | None = None,
) -> dict[str, Any]:
    """Train on `targets` over exactly `frames`; return the model record.

    Args:
        config: the full training config.
        targets: the per-frame box asset to learn.
        run_dir: where the run's checkpoint.pt and train.json live (resumable).
        artifact_dir: where published checkpoints go, by content hash.
        init: the record of a model to initialise from (its "checkpoint" and "sha256", and where it
            has them the "asset" and "partition" that made it: kept in this record's `init`), or None.
        nproc: > 1 trains under torchrun with that many processes (rank 0 writes; CenterPoint only).
        model: the model kind ("centerpoint", "bevfusion", "bevfusion-c").
        camera: the camera config of a camera model (None for CenterPoint).

    Raises:
        TrainingDataError / CheckpointError / TrainingConfigError: bad frames, targets, init, model
        kind or camera config, or a camera model with nproc > 1, before any training.
    """
    run_dir = Path(run_dir)
    check_camera_training(config, model, camera)
    if nproc > 1 and model in CAMERA_MODELS:
        raise TrainingDataError(f"a {model} model trains in one process, not {nproc}; set the resource's nproc to 1")
    data = build_training_set(log_dir, label_root, targets, config, frames=frames)
    init_path = Path(init["checkpoint"]) if init else None
    if init_path is not None and not init_path.is_file():
        raise TrainingDataError(f"init checkpoint {init_path} (sha256 {init['sha256'][:12]}) is missing; materialize it again")
    if nproc > 1:
        if existing_run(run_dir, config, data, init_path, replace=True) is None and run_dir.exists():
            shutil.rmtree(run_dir)
        train_under_torchrun(config, data.frames, log_dir=log_dir, label_root=label_root, targets=targets, run_dir=run_dir,
                             init=init_path, device=device, nproc=nproc)
    else:
        train_detector(config, data, run_dir, init=init_path, device=device, replace_other_run=True, model=model, camera=camera)
    summary = json.loads((run_dir / SUMMARY_NAME).read_text())
    sha = file_sha256(run_dir / CHECKPOINT_NAME)
    published = Path(artifact_dir) / f"{sha}.pt"
    if not published.exists():
        atomic_write(published, lambda tmp: shutil.copyfile(run_dir / CHECKPOINT_NAME, tmp))
    last = summary["epochs"][-1] if summary["epochs"] else {}
    return {
        "checkpoint": str(published), "sha256": sha, "run_dir": str(run_dir), "preset": config.preset,
        "classes": list(config.classes), "targets": {"asset": targets, "sha256": summary["targets_sha256"],
                                                      "boxes_used": summary["targets"].get("boxes_used")},
        "frames": frames_to_json(data.frames), "num_frames": len(data.frames),
        "model": model, "camera_config": camera.to_dict() if camera is not None else None,
        "init": _init_lineage(init_path, init) if init else None,
        "epochs": summary["epochs_done"], "final_loss": last.get("loss"), "seconds": summary["seconds"],
        "world_size": summary["world_size"], "device": summary["device"], "config": config.to_dict(),
    }


def _init_lineage(path: Path | None, init: dict[str, Any]) -> dict[str, Any]:
    """What a model was initialised from: the checkpoint file and SHA-256, and the asset (and partition) and kind that made it."""
    out: dict[str, Any] = {"checkpoint": str(path), "sha256": init["sha256"]}
    for key in ("asset", "partition", "model"):
        if key in init:
            out[key] = init[key]
    if "asset" in init and "model" not in init:
        out["model"] = "centerpoint"  # records written before model kinds
    return out
