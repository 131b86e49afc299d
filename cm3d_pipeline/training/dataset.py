"""The torch Dataset, batch sampler and collate function of detector training.

An item is addressed as (frame position, epoch): the epoch seeds that frame's augmentation
(`numpy.random.default_rng([seed, epoch, position])`), so any process, worker or resumed run
produces the same sample. The sampler shuffles per epoch with a generator seeded by
(seed, epoch) and gives each process its slice of every global batch.

For the camera models a `CameraData` adds each frame's images, intrinsics and poses: the LiDAR
half is drawn first from the frame's generator exactly as for CenterPoint (so the points,
boxes and targets are the same), the image augmentation after it, and the BEV augmentation's
matrix goes with the images as `bev_aug`. Without a `CameraData` samples and batches are what
they were before camera models existed (`camera` None).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from cm3d_pipeline.training.augment import augment_frame_with_matrix
from cm3d_pipeline.training.camera_data import CameraData, CameraFrame, collate_cameras
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.copy_paste import ObjectDatabase, paste_objects
from cm3d_pipeline.training.errors import TrainingDataError
from cm3d_pipeline.training.frames import FrameReader, FrameRef, FrameTargets
from cm3d_pipeline.training.fusion import CameraInputs
from cm3d_pipeline.training.targets import TaskTargets, assign_targets

logger = logging.getLogger(__name__)


@dataclass
class Sample:
    """One training frame after augmentation: points, its boxes, the head targets and, for the
    camera models, its camera half (None for CenterPoint)."""

    ref: FrameRef
    points: Tensor  # (N, 5) float32
    boxes: Tensor  # (M, 9) float32, LiDAR frame
    labels: Tensor  # (M,) int64
    targets: list[TaskTargets]
    camera: CameraFrame | None = None


@dataclass
class Batch:
    """Frames collated for the model.

    Attributes:
        points: (N, 5) float32 points of every frame; batch_index: (N,) int64 frame of each.
        targets: per task, TaskTargets with a leading batch dimension.
        refs: the frames, in batch order.
        camera: the frames' camera inputs (camera models), None for CenterPoint.
    """

    points: Tensor
    batch_index: Tensor
    targets: list[TaskTargets]
    refs: list[FrameRef]
    camera: CameraInputs | None = None

    @property
    def size(self) -> int:
        return len(self.refs)

    def empty_refs(self) -> list[FrameRef]:
        """Frames of the batch with no points inside the grid."""
        counts = torch.bincount(self.batch_index, minlength=self.size)
        return [ref for ref, n in zip(self.refs, counts.tolist()) if n == 0]

    def to(self, device: torch.device | str) -> "Batch":
        return Batch(self.points.to(device), self.batch_index.to(device), [t.to(device) for t in self.targets], self.refs,
                     None if self.camera is None else self.camera.to(device))


def crop_to_range(points: NDArray, boxes: NDArray, labels: NDArray, point_range: Sequence[float]) -> tuple[NDArray, NDArray, NDArray]:
    """Points inside the grid's range and boxes whose centre is inside its x/y range."""
    r = point_range
    p_in = ((points[:, 0] >= r[0]) & (points[:, 0] < r[3]) & (points[:, 1] >= r[1]) & (points[:, 1] < r[4])
            & (points[:, 2] >= r[2]) & (points[:, 2] < r[5]))
    b_in = (boxes[:, 0] >= r[0]) & (boxes[:, 0] < r[3]) & (boxes[:, 1] >= r[1]) & (boxes[:, 1] < r[4])
    return points[p_in], boxes[b_in], labels[b_in]


class TrainingDataset(torch.utils.data.Dataset):
    """Training frames with their targets.

    Args:
        frames: the frames, in a fixed order (positions are indices into it).
        targets: each frame's target boxes (LiDAR frame).
        reader: reads points.
        config: the training config (grid, augmentation, targets, seed).
        database: object database for copy-paste (used only when `config.augment.copy_paste`).
        augment: False gives the frames as stored (evaluation, tests).
        camera: reads the frames' camera half (the camera models); None = LiDAR only.
    """

    def __init__(self, frames: Sequence[FrameRef], targets: dict[FrameRef, FrameTargets], reader: FrameReader,
                 config: TrainingConfig, database: ObjectDatabase | None = None, augment: bool = True,
                 camera: CameraData | None = None) -> None:
        self.frames = list(frames)
        self.targets = targets
        self.reader = reader
        self.config = config
        self.database = database
        self.augment = augment
        self.camera = camera
        self._cache: dict[FrameRef, NDArray] = {}
        self.empty_frames: set[FrameRef] = set()

    def __len__(self) -> int:
        return len(self.frames)

    def points(self, ref: FrameRef) -> NDArray:
        """A frame's points, from memory when `data.cache_frames` is on."""
        if ref in self._cache:
            return self._cache[ref]
        pts = self.reader.points(ref)
        if self.config.data.cache_frames:
            self._cache[ref] = pts
        return pts

    def __getitem__(self, item: int | tuple[int, int]) -> Sample:
        position, epoch = item if isinstance(item, tuple) else (item, 0)
        ref = self.frames[position]
        points = np.asarray(self.points(ref), dtype=np.float32)
        t = self.targets[ref]
        boxes, labels = t.boxes.astype(np.float32), t.labels
        rng, bev_aug = None, None
        if self.augment:
            rng = np.random.default_rng([self.config.optim.seed, epoch, position])
            aug = self.config.augment
            if aug.copy_paste and self.database is not None and len(self.database):
                counts = {i: aug.copy_paste_counts.get(name, 0) for i, name in enumerate(self.config.classes)}
                objects = self.database.sample(boxes, counts, rng, exclude=ref)
                points, boxes, labels = paste_objects(points, boxes, labels, objects)
            points, boxes, bev_aug = augment_frame_with_matrix(points, boxes, rng, aug)
        # after every LiDAR draw, so the LiDAR half is the same with or without cameras
        camera = self.camera.frame(ref, rng, bev_aug) if self.camera is not None else None
        points, boxes, labels = crop_to_range(points, boxes, labels, self.config.grid.point_range_m)
        if len(points) == 0:
            # nothing to learn from: no points means no evidence for the boxes either
            if ref not in self.empty_frames:
                logger.warning("frame %s has no points inside the grid; trained as an empty frame", ref)
                self.empty_frames.add(ref)
            boxes, labels = boxes[:0], labels[:0]
        boxes_t, labels_t = torch.from_numpy(np.ascontiguousarray(boxes)), torch.from_numpy(np.ascontiguousarray(labels))
        return Sample(ref, torch.from_numpy(np.ascontiguousarray(points)), boxes_t, labels_t,
                      assign_targets(boxes_t, labels_t, self.config), camera)


def collate(samples: list[Sample]) -> Batch:
    """Concatenate points with a frame index, stack the targets task by task and the camera
    halves into CameraInputs (when the samples have them: all or none)."""
    points = torch.cat([s.points for s in samples]) if samples else torch.zeros(0, 5)
    index = torch.cat([torch.full((len(s.points),), i, dtype=torch.int64) for i, s in enumerate(samples)])
    targets = [TaskTargets.stack([s.targets[t] for s in samples]) for t in range(len(samples[0].targets))]
    with_camera = [s.camera is not None for s in samples]
    if any(with_camera) and not all(with_camera):
        raise TrainingDataError("collate: some samples have camera inputs and others not")
    camera = collate_cameras([s.camera for s in samples if s.camera is not None]) if all(with_camera) and samples else None
    return Batch(points, index, targets, [s.ref for s in samples], camera)


class EpochBatchSampler(torch.utils.data.Sampler):
    """This process's share of each global batch of one epoch, as (position, epoch) items.

    The epoch's order is a permutation drawn from a generator seeded by (seed, epoch); global
    batch g holds order[g*B:(g+1)*B] (incomplete last batches are dropped) and process r of W
    takes its contiguous B/W slice.
    """

    def __init__(self, num_frames: int, global_batch: int, *, seed: int, epoch: int, rank: int = 0, world_size: int = 1) -> None:
        if global_batch % world_size:
            raise ValueError(f"global batch {global_batch} is not divisible by {world_size} processes")
        self.num_frames, self.global_batch = num_frames, global_batch
        self.seed, self.epoch, self.rank, self.world_size = seed, epoch, rank, world_size

    def __len__(self) -> int:
        return self.num_frames // self.global_batch

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        g = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        order = torch.randperm(self.num_frames, generator=g).tolist()
        per_rank = self.global_batch // self.world_size
        for b in range(len(self)):
            batch = order[b * self.global_batch:(b + 1) * self.global_batch]
            yield [(p, self.epoch) for p in batch[self.rank * per_rank:(self.rank + 1) * per_rank]]
