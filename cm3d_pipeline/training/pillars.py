"""Pillarisation by tensor ops, the PillarFeatureNet and the scatter to the BEV canvas.

No spconv, torch-scatter, numba or custom kernels: points are sorted by pillar key, grouped with
`unique_consecutive`, capped per pillar by their rank in the group, and pooled with
`scatter_reduce(amax)`. Every point feeds the network through per-point layers, so there is no
zero padding to a (pillars, points) block; a pillar's feature is the maximum over its real
points (the official code also pools the padded zeros, which after BN are not zero).

Point layout in: (N, 5) float32 x, y, z (metres, keyframe LiDAR frame), intensity, time lag s.
Per-point network input: those 5 + offsets to the pillar's point mean (3) + offsets to the
pillar's centre in x, y (2) = 10 features.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from cm3d_pipeline.training.config import GridConfig

POINT_FEATURES = 5
PFN_INPUT_FEATURES = POINT_FEATURES + 3 + 2


@dataclass(frozen=True)
class Pillars:
    """The points of a batch grouped into pillars.

    Attributes:
        points: (N', 5) float kept points, sorted by pillar.
        pillar_of_point: (N',) int64 index into the pillars of each kept point.
        pillar_keys: (P,) int64 flat BEV key b * ny * nx + iy * nx + ix of each pillar.
        batch_size: frames in the batch.
    """

    points: Tensor
    pillar_of_point: Tensor
    pillar_keys: Tensor
    batch_size: int

    @property
    def num_pillars(self) -> int:
        return int(self.pillar_keys.numel())


class Pillarizer(nn.Module):
    """Groups the points of a batch into the pillars of a `GridConfig` (no parameters)."""

    def __init__(self, grid: GridConfig) -> None:
        super().__init__()
        self.grid = grid
        self.nx, self.ny = grid.grid_shape

    def forward(self, points: Tensor, batch_index: Tensor, batch_size: int) -> Pillars:
        """Group points into pillars.

        Args:
            points: (N, 5) float points of every frame of the batch.
            batch_index: (N,) int64 frame of each point, in [0, batch_size).
            batch_size: frames in the batch (a frame may have no points).

        Returns:
            Pillars with at most `max_points_per_pillar` points per pillar and at most
            `max_pillars_train` (in training mode) or `max_pillars_test` pillars per frame.
        """
        r = self.grid.point_range_m
        size_x, size_y = self.grid.pillar_size_m
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        inside = (x >= r[0]) & (x < r[3]) & (y >= r[1]) & (y < r[4]) & (z >= r[2]) & (z < r[5])
        points, batch_index = points[inside], batch_index[inside]
        ix = ((points[:, 0] - r[0]) / size_x).floor().long().clamp_(0, self.nx - 1)
        iy = ((points[:, 1] - r[1]) / size_y).floor().long().clamp_(0, self.ny - 1)
        keys = batch_index.long() * (self.nx * self.ny) + iy * self.nx + ix
        keys, order = torch.sort(keys, stable=True)  # stable: within a pillar the input order is kept
        points = points[order]
        pillar_keys, pillar_of_point, counts = torch.unique_consecutive(keys, return_inverse=True, return_counts=True)
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(len(keys), device=keys.device) - starts[pillar_of_point]
        keep = rank < self.grid.max_points_per_pillar
        max_pillars = self.grid.max_pillars_train if self.training else self.grid.max_pillars_test
        keep_pillar = self._densest_pillars(pillar_keys, counts, max_pillars)
        if keep_pillar is not None:
            keep &= keep_pillar[pillar_of_point]
            new_index = torch.cumsum(keep_pillar.long(), 0) - 1
            pillar_keys = pillar_keys[keep_pillar]
            pillar_of_point = new_index[pillar_of_point]
        return Pillars(points[keep], pillar_of_point[keep], pillar_keys, batch_size)

    def _densest_pillars(self, pillar_keys: Tensor, counts: Tensor, max_pillars: int) -> Tensor | None:
        """(P,) bool keeping at most `max_pillars` per frame, the densest first; None keeps all."""
        frame = pillar_keys // (self.nx * self.ny)
        per_frame = torch.bincount(frame)
        if per_frame.numel() == 0 or int(per_frame.max()) <= max_pillars:
            return None
        # order pillars by (frame, -count, key): keys are sorted, so two stable sorts do it
        order = torch.argsort(-counts, stable=True)
        order = order[torch.argsort(frame[order], stable=True)]
        first = torch.cumsum(per_frame, 0) - per_frame
        rank = torch.empty_like(order)
        rank[order] = torch.arange(len(order), device=order.device) - first[frame[order]]
        return rank < max_pillars


class PillarFeatureNet(nn.Module):
    """Per-point linear + BN + ReLU layers, max-pooled per pillar (PointPillars' PFN).

    Every layer but the last emits half its channels per point and concatenates the pillar
    maximum of those as the other half, as the official PFNLayer does.

    Args:
        filters: output channels of each layer; the last is the BEV feature size.
        grid: the pillar grid (for the pillar-centre offsets).
        bn_momentum: BatchNorm running-statistics momentum.
    """

    def __init__(self, filters: tuple[int, ...], grid: GridConfig, bn_momentum: float = 0.01) -> None:
        super().__init__()
        self.grid = grid
        self.nx, self.ny = grid.grid_shape
        layers = []
        in_ch = PFN_INPUT_FEATURES
        for i, out_ch in enumerate(filters):
            last = i == len(filters) - 1
            units = out_ch if last else out_ch // 2
            layers.append(nn.ModuleDict({"linear": nn.Linear(in_ch, units, bias=False),
                                         "norm": nn.BatchNorm1d(units, eps=1e-3, momentum=bn_momentum)}))
            in_ch = out_ch
        self.layers = nn.ModuleList(layers)
        self.out_channels = filters[-1]

    def point_features(self, pillars: Pillars) -> Tensor:
        """(N', 10) network input: raw features, offsets to the pillar mean and to its centre."""
        pts, idx = pillars.points, pillars.pillar_of_point
        count = torch.zeros(pillars.num_pillars, device=pts.device, dtype=pts.dtype).index_add_(
            0, idx, torch.ones_like(pts[:, 0]))
        mean = torch.zeros(pillars.num_pillars, 3, device=pts.device, dtype=pts.dtype).index_add_(0, idx, pts[:, :3])
        mean = mean / count.clamp(min=1)[:, None]
        r = self.grid.point_range_m
        size_x, size_y = self.grid.pillar_size_m
        cell = pillars.pillar_keys % (self.nx * self.ny)
        centre_x = (cell % self.nx).to(pts.dtype) * size_x + (r[0] + size_x / 2)
        centre_y = (cell // self.nx).to(pts.dtype) * size_y + (r[1] + size_y / 2)
        return torch.cat([pts, pts[:, :3] - mean[idx],
                          (pts[:, 0] - centre_x[idx])[:, None], (pts[:, 1] - centre_y[idx])[:, None]], dim=1)

    def forward(self, pillars: Pillars) -> Tensor:
        """(P, C) feature of each pillar."""
        x = self.point_features(pillars)
        idx = pillars.pillar_of_point
        pooled = x.new_zeros(pillars.num_pillars, 1)
        for i, layer in enumerate(self.layers):
            x = torch.relu(layer["norm"](layer["linear"](x)))
            pooled = _pillar_max(x, idx, pillars.num_pillars)
            if i < len(self.layers) - 1:
                x = torch.cat([x, pooled[idx]], dim=1)
        return pooled


def _pillar_max(x: Tensor, pillar_of_point: Tensor, num_pillars: int) -> Tensor:
    """(P, C) maximum of per-point features (N, C) over each pillar's points (features >= 0)."""
    out = x.new_zeros(num_pillars, x.shape[1])
    return out.scatter_reduce(0, pillar_of_point[:, None].expand(-1, x.shape[1]), x, reduce="amax", include_self=True)


def scatter_to_bev(features: Tensor, pillar_keys: Tensor, batch_size: int, grid: GridConfig) -> Tensor:
    """(B, C, ny, nx) canvas with each pillar's feature at its cell, zeros elsewhere."""
    nx, ny = grid.grid_shape
    canvas = features.new_zeros(batch_size * ny * nx, features.shape[1])
    canvas[pillar_keys] = features
    return canvas.view(batch_size, ny, nx, -1).permute(0, 3, 1, 2).contiguous()
