"""Helpers for the training tests: label stores written without Dagster, small configs, perfect outputs."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import torch

from cm3d_pipeline.boxes import empty_boxes
from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.scenes import discover_logs, frame_key
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.training.config import GridConfig, TrainingConfig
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


def reference_pillar_groups(points: np.ndarray, batch: np.ndarray, grid: GridConfig) -> dict[tuple[int, int, int], list[int]]:
    """The plain version: a dict from (frame, row, column) to the first max_points in-range point indices."""
    r, (sx, sy) = grid.point_range_m, grid.pillar_size_m
    groups: dict[tuple[int, int, int], list[int]] = {}
    for i, (p, b) in enumerate(zip(points, batch)):
        if not (r[0] <= p[0] < r[3] and r[1] <= p[1] < r[4] and r[2] <= p[2] < r[5]):
            continue
        key = (int(b), int((p[1] - r[1]) // sy), int((p[0] - r[0]) // sx))
        if len(groups.setdefault(key, [])) < grid.max_points_per_pillar:
            groups[key].append(i)
    return groups
