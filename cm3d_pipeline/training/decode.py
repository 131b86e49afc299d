"""Head outputs to boxes: sigmoid heatmaps, peaks, top-K, score threshold, circle NMS, cap.

Boxes out are in the keyframe LiDAR frame, (K, 9) [x, y, z, length, width, height, yaw, vx, vy]
(the layout of `targets`), so `assign_targets` followed by decoding a perfect output returns
the input boxes. NMS is the project's circle NMS (`labeling.nms3d.circle_nms_indices`) per class.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from cm3d_pipeline.labeling.nms3d import circle_nms_indices
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.head import DetectorOutput


@dataclass(frozen=True)
class FrameDetections:
    """One frame's detections, sorted by descending score.

    Attributes:
        boxes: (K, 9) float64 [x, y, z, length, width, height, yaw, vx, vy], keyframe LiDAR frame.
        scores: (K,) float64 in (score_threshold, 1].
        labels: (K,) int64 indices into the config's classes.
    """

    boxes: NDArray
    scores: NDArray
    labels: NDArray

    def __len__(self) -> int:
        return len(self.scores)


@torch.no_grad()
def decode_detections(output: DetectorOutput, config: TrainingConfig) -> list[FrameDetections]:
    """Detections of every frame of a batch."""
    dec = config.decode
    H, W = config.head_shape
    cell_x, cell_y = config.head_cell_m
    x_min, y_min = config.grid.point_range_m[0], config.grid.point_range_m[1]
    batch = output.tasks[0].heatmap.shape[0]
    per_frame: list[list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]] = [[] for _ in range(batch)]
    first = 0
    for task in output.tasks:
        heat = torch.sigmoid(task.heatmap.float())
        if dec.peak_max_pool:
            heat = heat * (F.max_pool2d(heat, 3, stride=1, padding=1) == heat)
        C = heat.shape[1]
        k = min(dec.pre_max_boxes, C * H * W)
        scores, flat = heat.view(batch, -1).topk(k, dim=1)
        channel, cell = flat // (H * W), flat % (H * W)
        row, col = cell // W, cell % W
        code = task.box.float().view(batch, task.box.shape[1], -1)
        code = code.gather(2, cell[:, None, :].expand(-1, code.shape[1], -1)).transpose(1, 2)  # (B, k, 10)
        x = (col.float() + code[..., 0]) * cell_x + x_min
        y = (row.float() + code[..., 1]) * cell_y + y_min
        size = code[..., 3:6].clamp(max=10.0).exp()  # log sizes; the clamp only guards untrained outputs
        yaw = torch.atan2(code[..., 8], code[..., 9])
        boxes = torch.cat([x[..., None], y[..., None], code[..., 2:3], size, yaw[..., None], code[..., 6:8]], dim=-1)
        for b in range(batch):
            keep = scores[b] > dec.score_threshold
            per_frame[b].append((boxes[b][keep], scores[b][keep], channel[b][keep] + first))
        first += C
    return [_nms_and_cap(parts, config) for parts in per_frame]


def _nms_and_cap(parts: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]], config: TrainingConfig) -> FrameDetections:
    boxes = torch.cat([p[0] for p in parts]).cpu().double().numpy()
    scores = torch.cat([p[1] for p in parts]).cpu().double().numpy()
    labels = torch.cat([p[2] for p in parts]).cpu().numpy().astype(np.int64)
    keep = []
    for label in np.unique(labels):
        rows = np.flatnonzero(labels == label)
        threshold = config.decode.nms_thresholds_m2.get(config.classes[label])
        keep.append(rows if threshold is None else rows[circle_nms_indices(boxes[rows, :2], scores[rows], threshold)])
    kept = np.concatenate(keep) if keep else np.zeros(0, np.int64)
    order = kept[np.argsort(-scores[kept], kind="stable")][: config.decode.post_max_boxes]
    return FrameDetections(boxes[order].reshape(-1, 9), scores[order], labels[order])
