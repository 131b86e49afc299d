"""A training set: frames, their validated targets and the reader of their points, built in one call.

Everything a run needs is checked here, before any training: the target asset exists, every
chosen scene has a log and every frame has targets, every box is finite with positive size,
and at least one frame is left.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.storage import as_path
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.errors import TrainingDataError
from cm3d_pipeline.training.frames import FrameReader, FrameRef, FrameTargets, TargetStats, load_targets, training_frames

logger = logging.getLogger(__name__)


@dataclass
class TrainingSet:
    """What a run trains on.

    Attributes:
        frames: the training frames, in a fixed order.
        targets: each frame's boxes in its LiDAR frame.
        reader: reads the frames' points.
        stats: what happened to the stored boxes (classes dropped, sources).
        description: where the targets came from, for train.json.
    """

    frames: list[FrameRef]
    targets: dict[FrameRef, FrameTargets]
    reader: FrameReader
    stats: TargetStats = field(default_factory=TargetStats)
    description: dict[str, Any] = field(default_factory=dict)

    def digest(self) -> str:
        """SHA-256 over the frames and their target arrays: changes when any target changes."""
        h = hashlib.sha256()
        for ref in self.frames:
            t = self.targets[ref]
            h.update(f"{ref.scene}/{ref.frame}:{len(t.labels)};".encode())
            h.update(np.ascontiguousarray(t.boxes, dtype=np.float32).tobytes())
            h.update(np.ascontiguousarray(t.labels, dtype=np.int64).tobytes())
        return h.hexdigest()


def build_training_set(log_dir: str | Path, label_root: str | Path, asset: str, config: TrainingConfig, *,
                       scenes: Sequence[str] | None = None, frames: Sequence[FrameRef] | None = None) -> TrainingSet:
    """Frames and targets of a target asset, validated.

    Args:
        log_dir: the sensor-log folder (points, poses).
        label_root: the label store holding `asset` (and `lidar_sweeps` when points come from there).
        asset: the per-frame box asset to learn, e.g. "ground_truth_boxes" or "fused_pseudo_labels".
        config: the training config (classes, points source, min box points).
        scenes: train on every keyframe of these scenes (default: every scene the asset has).
        frames: train on exactly these frames instead (e.g. a label budget's subset).

    Raises:
        TrainingDataError: see the module docstring; the message names the asset, scene or frame.
    """
    store = LabelStore(label_root)
    reader = FrameReader(log_dir, config.data, labels=store)
    if frames is None:
        chosen = training_frames(store, asset, reader, scenes)
    else:
        chosen = sorted(set(frames))
        if not chosen:
            raise TrainingDataError(f"target asset {asset!r}: no frames were chosen")
        missing = [str(r) for r in chosen if store.find(asset, r.scene, r.key) is None]
        if missing:
            listed = ", ".join(missing[:8]) + (" ..." if len(missing) > 8 else "")
            raise TrainingDataError(f"target asset {asset!r}: {len(missing)} of the {len(chosen)} frames have no stored boxes "
                                    f"({listed}); materialize them first")
    targets, stats = load_targets(store, asset, chosen, reader, config.classes, config.data.min_box_points)
    if stats.frames_failed_alone:
        logger.warning("target asset %s: %d frames failed alone when labeled and are left out: %s", asset,
                       len(stats.frames_failed_alone), "; ".join(f"{k}: {v}" for k, v in list(stats.frames_failed_alone.items())[:3]))
        chosen = [r for r in chosen if r in targets]
    if stats.boxes_used == 0:
        dropped = f"; boxes dropped by class: {dict(stats.dropped_by_class)}" if stats.dropped_by_class else ""
        raise TrainingDataError(f"target asset {asset!r}: none of the {len(chosen)} frames has a box of the detector's "
                                f"classes ({', '.join(config.classes)}){dropped}")
    description = {"asset": asset, "label_root": str(as_path(label_root)), "log_dir": str(as_path(log_dir)), **stats.to_dict()}
    if stats.dropped_by_class:
        logger.info("target asset %s: dropped boxes of classes outside the detector: %s", asset, dict(stats.dropped_by_class))
    return TrainingSet(chosen, targets, reader, stats, description)
