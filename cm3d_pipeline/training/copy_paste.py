"""Copy-paste augmentation (GT-AUG): an object database from the training targets, pasted into frames.

The database holds, per class, each target box with the points inside it (keyframe LiDAR
frame of its source frame). A frame gets up to `copy_paste_counts[class]` objects per class,
pasted where they were: candidates that overlap (rotated BEV IoU > 0) a box of the frame or an
already accepted candidate are rejected, the frame's points inside accepted boxes are removed,
and the objects' points added. Off for pseudo-label pre-training (noisy boxes carry noisy
points), on for ground-truth fine-tuning (METHOD.md section 3).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.boxes import points_in_boxes
from cm3d_pipeline.evaluation.iou import bev_iou_matrix
from cm3d_pipeline.training.frames import FrameRef, FrameTargets

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DatabaseObject:
    """A target box and its points.

    Attributes:
        box: (9,) float32 [x, y, z, length, width, height, yaw, vx, vy], source LiDAR frame.
        label: class index.
        points: (n, 5) float32 points inside the box.
        source: the frame it came from.
    """

    box: NDArray
    label: int
    points: NDArray
    source: FrameRef


class ObjectDatabase:
    """Objects of the training targets grouped by class index."""

    def __init__(self, objects: Mapping[int, list[DatabaseObject]]) -> None:
        self.objects = {label: list(items) for label, items in objects.items() if items}

    def __len__(self) -> int:
        return sum(len(v) for v in self.objects.values())

    def counts(self) -> dict[int, int]:
        return {label: len(items) for label, items in sorted(self.objects.items())}

    @classmethod
    def build(cls, frames: Iterable[FrameRef], targets: Mapping[FrameRef, FrameTargets],
              load_points: Callable[[FrameRef], NDArray], min_points: int) -> "ObjectDatabase":
        """Cut every target box with at least `min_points` points out of its frame."""
        objects: dict[int, list[DatabaseObject]] = {}
        for ref in frames:
            t = targets[ref]
            if len(t.labels) == 0:
                continue
            points = load_points(ref)
            inside = points_in_boxes(points[:, :3], t.boxes[:, :3], t.boxes[:, 3:6], t.boxes[:, 6])
            for b in np.flatnonzero(inside.sum(axis=1) >= min_points):
                objects.setdefault(int(t.labels[b]), []).append(
                    DatabaseObject(t.boxes[b].copy(), int(t.labels[b]), points[inside[b]].copy(), ref))
        return cls(objects)

    def sample(self, boxes: NDArray, counts_by_label: Mapping[int, int], rng: np.random.Generator,
               exclude: FrameRef | None = None) -> list[DatabaseObject]:
        """Draw objects per class (without replacement) that overlap neither `boxes` nor each other.

        Objects cut from `exclude` (the frame being augmented) are never drawn.
        """
        candidates: list[DatabaseObject] = []
        for label, count in sorted(counts_by_label.items()):
            pool = [o for o in self.objects.get(label, []) if o.source != exclude]
            if count <= 0 or not pool:
                continue
            for i in rng.choice(len(pool), size=min(count, len(pool)), replace=False):
                candidates.append(pool[int(i)])
        if not candidates:
            return []
        cand_bev = np.stack([o.box[[0, 1, 3, 4, 6]] for o in candidates]).astype(np.float64)
        ok = np.ones(len(candidates), dtype=bool)
        if len(boxes):
            ok &= ~(bev_iou_matrix(cand_bev, boxes[:, [0, 1, 3, 4, 6]].astype(np.float64)) > 0).any(axis=1)
        among = bev_iou_matrix(cand_bev, cand_bev) > 0
        accepted: list[int] = []
        for i in np.flatnonzero(ok):  # one step per candidate (tens), not per point
            if not among[i, accepted].any():
                accepted.append(int(i))
        return [candidates[i] for i in accepted]


def paste_objects(points: NDArray, boxes: NDArray, labels: NDArray,
                  objects: list[DatabaseObject]) -> tuple[NDArray, NDArray, NDArray]:
    """The frame with `objects` pasted: their points replace the frame's points inside their boxes."""
    if not objects:
        return points, boxes, labels
    new_boxes = np.stack([o.box for o in objects]).astype(boxes.dtype)
    inside = points_in_boxes(points[:, :3], new_boxes[:, :3], new_boxes[:, 3:6], new_boxes[:, 6]).any(axis=0)
    points = np.concatenate([points[~inside]] + [o.points.astype(points.dtype) for o in objects])
    return (points, np.concatenate([boxes, new_boxes]),
            np.concatenate([labels, np.array([o.label for o in objects], dtype=labels.dtype)]))
