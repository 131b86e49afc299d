"""CenterPoint training targets: Gaussian heatmaps and box codes at object centres.

Boxes in: (M, 9) float [x, y, z, length, width, height, yaw, vx, vy] in the keyframe LiDAR
frame (the internal convention: length along the heading, z the box centre), labels (M,)
int64 indices into `TrainingConfig.classes`. Per task group the targets are a heatmap with a
Gaussian peak of exactly 1 at each object's centre cell, and for up to `max_objects` objects
the flat cell index, a validity mask and the box code (`config.BOX_CODE`).
Cell of a point: column floor((x - x_min) / cell_x), row floor((y - y_min) / cell_y).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from cm3d_pipeline.training.config import BOX_CODE, TrainingConfig

BOX_DIMS = 9  # x, y, z, length, width, height, yaw, vx, vy


@dataclass
class TaskTargets:
    """Targets of one task group; tensors carry a leading batch dimension once collated.

    Attributes:
        heatmap: (C_task, H, W) float32 in [0, 1].
        index: (K,) int64 flat cell index row * W + column of each object slot.
        mask: (K,) bool, True for slots that hold an object.
        box: (K, 10) float32 box code of each slot (zeros where mask is False).
    """

    heatmap: Tensor
    index: Tensor
    mask: Tensor
    box: Tensor

    @staticmethod
    def stack(items: list["TaskTargets"]) -> "TaskTargets":
        """Batch per-frame targets of the same task."""
        return TaskTargets(*(torch.stack([getattr(t, f) for t in items]) for f in ("heatmap", "index", "mask", "box")))

    def to(self, device: torch.device | str) -> "TaskTargets":
        return TaskTargets(self.heatmap.to(device), self.index.to(device), self.mask.to(device), self.box.to(device))


def gaussian_radius(length_cells: Tensor, width_cells: Tensor, min_overlap: float) -> Tensor:
    """CornerNet's radius (as CenterPoint uses it): the smallest of its three cases, per box.

    Args:
        length_cells, width_cells: (M,) box size in head cells.
        min_overlap: IoU a box shifted by the radius must keep.
    """
    h, w = length_cells.double(), width_cells.double()
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1 ** 2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + torch.sqrt(b2 ** 2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + torch.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3).float()


def draw_heatmap(cells: Tensor, radius: Tensor, channel: Tensor, num_channels: int, height: int, width: int) -> Tensor:
    """(C, H, W) heatmap: per object a Gaussian over a (2r+1)^2 window, sigma = (2r+1)/6, peak 1.

    Overlapping Gaussians of one channel combine by maximum (CenterNet's draw_gaussian).

    Args:
        cells: (M, 2) int64 (column, row) of each object's centre cell, inside the grid.
        radius: (M,) int64 radius in cells.
        channel: (M,) int64 heatmap channel of each object.
    """
    heatmap = torch.zeros(num_channels * height * width, dtype=torch.float32)
    if len(cells) == 0:
        return heatmap.view(num_channels, height, width)
    reach = int(radius.max())
    offsets = torch.arange(-reach, reach + 1)
    dy, dx = torch.meshgrid(offsets, offsets, indexing="ij")
    dx, dy = dx.reshape(1, -1), dy.reshape(1, -1)
    r = radius[:, None]
    sigma = (2 * r + 1).float() / 6
    value = torch.exp(-(dx ** 2 + dy ** 2).float() / (2 * sigma ** 2))
    col, row = cells[:, :1] + dx, cells[:, 1:] + dy
    valid = (dx.abs() <= r) & (dy.abs() <= r) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    flat = channel[:, None] * (height * width) + row * width + col
    heatmap.scatter_reduce_(0, flat[valid], value[valid], reduce="amax")
    return heatmap.view(num_channels, height, width)


def assign_targets(boxes: Tensor, labels: Tensor, config: TrainingConfig) -> list[TaskTargets]:
    """Targets of one frame, one TaskTargets per task group.

    Boxes whose centre falls outside the grid are not targets; beyond `max_objects` the nearest
    to the sensor are kept. NaN velocities (unknown) become 0.

    Args:
        boxes: (M, 9) float, keyframe LiDAR frame.
        labels: (M,) int64 class indices into config.classes.
    """
    boxes = boxes.float()
    labels = labels.long()
    H, W = config.head_shape
    cell_x, cell_y = config.head_cell_m
    r = config.grid.point_range_m
    cx = (boxes[:, 0] - r[0]) / cell_x
    cy = (boxes[:, 1] - r[1]) / cell_y
    col, row = cx.floor().long(), cy.floor().long()
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    keep = torch.nonzero(inside).flatten()
    limit = config.targets.max_objects
    if len(keep) > limit:
        dist = boxes[keep, :2].norm(dim=1)
        keep = keep[torch.argsort(dist, stable=True)[:limit]]
        keep = keep.sort().values
    boxes, labels, cx, cy, col, row = boxes[keep], labels[keep], cx[keep], cy[keep], col[keep], row[keep]
    radius = gaussian_radius(boxes[:, 3] / cell_x, boxes[:, 4] / cell_y, config.targets.gaussian_min_overlap)
    radius = torch.clamp(radius.floor().long(), min=config.targets.min_radius_cells)
    code = torch.stack([
        cx - col, cy - row, boxes[:, 2], boxes[:, 3].log(), boxes[:, 4].log(), boxes[:, 5].log(),
        torch.nan_to_num(boxes[:, 7], nan=0.0), torch.nan_to_num(boxes[:, 8], nan=0.0),
        torch.sin(boxes[:, 6]), torch.cos(boxes[:, 6]),
    ], dim=1)
    out = []
    first = 0
    for group in config.data.task_groups:
        in_task = (labels >= first) & (labels < first + len(group))
        sel = torch.nonzero(in_task).flatten()
        cells = torch.stack([col[sel], row[sel]], dim=1)
        heatmap = draw_heatmap(cells, radius[sel], labels[sel] - first, len(group), H, W)
        index = torch.zeros(limit, dtype=torch.int64)
        mask = torch.zeros(limit, dtype=torch.bool)
        box = torch.zeros(limit, len(BOX_CODE), dtype=torch.float32)
        n = len(sel)
        index[:n] = row[sel] * W + col[sel]
        mask[:n] = True
        box[:n] = code[sel]
        out.append(TaskTargets(heatmap, index, mask, box))
        first += len(group)
    return out
