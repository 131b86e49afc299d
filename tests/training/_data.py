"""Helpers for the training tests: label stores written without Dagster, small configs, perfect outputs."""

from __future__ import annotations

import shutil
from pathlib import Path

import torch

from cm3d_pipeline.boxes import empty_boxes
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.scenes import discover_logs, frame_key
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.head import DetectorOutput, TaskOutput
from cm3d_pipeline.training.targets import TaskTargets

# the tiny preset, 1 epoch, batch 2: what most tests train
FAST = {"optim.epochs": 1, "optim.batch_size": 2}


def store_ground_truth(log_dir: Path, label_dir: Path, asset: str = "ground_truth_boxes") -> LabelStore:
    """Write every keyframe's annotations as `asset` (what the ground_truth_boxes asset stores)."""
    store = LabelStore(label_dir)
    for scene, log_file in discover_logs(log_dir).items():
        with SceneLog(log_file.path) as log:
            for i in range(log.num_keyframes):
                table = log.keyframe(i).annotations
                store.write(asset, table if table is not None else empty_boxes(), scene=scene, frame=frame_key(i))
    return store


def copy_root(src: Path, dst: Path) -> Path:
    """A writable copy of a training root (logs and labels)."""
    shutil.copytree(src, dst)
    return dst


def tiny(**overrides: object) -> TrainingConfig:
    """The tiny preset with dotted overrides."""
    return TrainingConfig.preset_config("tiny").with_overrides(**overrides)


def perfect_output(targets: list[TaskTargets], config: TrainingConfig) -> DetectorOutput:
    """A head output that encodes `targets` exactly (per-frame targets, batch of one)."""
    H, W = config.head_shape
    tasks = []
    for t in targets:
        logits = torch.logit(t.heatmap.clamp(1e-6, 1 - 1e-6))[None]
        box = torch.zeros(1, t.box.shape[1], H * W)
        box[0, :, t.index[t.mask]] = t.box[t.mask].T
        tasks.append(TaskOutput(logits, box.view(1, -1, H, W)))
    return DetectorOutput(tasks)
