"""CenterPoint with a PointPillars encoder, composed from its parts (torchvision FCOS style).

`CenterPoint(pillarizer, encoder, backbone, neck, head)` takes each part as a module;
`build_centerpoint(config)` makes the default parts from a `TrainingConfig`. The device follows
the inputs; weights are initialised from the torch generator state at construction, so callers
that want reproducible weights build under `torch.random.fork_rng` with a seed
(`build_centerpoint(config, seed=...)` does).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from cm3d_pipeline.training.backbone import SecondBackbone, SecondFPN
from cm3d_pipeline.training.config import TrainingConfig
from cm3d_pipeline.training.head import CenterHead, DetectorOutput
from cm3d_pipeline.training.pillars import PillarFeatureNet, Pillarizer, scatter_to_bev


class CenterPoint(nn.Module):
    """LiDAR-only CenterPoint.

    Args:
        pillarizer: groups points into pillars.
        encoder: pillar features (P, C) from the grouped points.
        backbone: list of BEV feature maps at increasing strides.
        neck: one map at the head stride.
        head: per-task heatmaps and box codes.
        config: the TrainingConfig the parts were built for (kept for decoding and checkpoints).

    Forward:
        points: (N, 5) float32 x, y, z, intensity, time lag (keyframe LiDAR frame) of all frames;
        batch_index: (N,) int64 frame of each point; batch_size: number of frames.
        Returns a DetectorOutput with maps of shape (B, ., H, W), `config.head_shape`.
    """

    def __init__(self, pillarizer: Pillarizer, encoder: PillarFeatureNet, backbone: SecondBackbone, neck: SecondFPN,
                 head: CenterHead, config: TrainingConfig) -> None:
        super().__init__()
        self.pillarizer = pillarizer
        self.encoder = encoder
        self.backbone = backbone
        self.neck = neck
        self.head = head
        self.config = config

    def bev_features(self, points: Tensor, batch_index: Tensor, batch_size: int) -> Tensor:
        """(B, C, ny, nx) pillar canvas."""
        pillars = self.pillarizer(points, batch_index, batch_size)
        features = self.encoder(pillars)
        return scatter_to_bev(features, pillars.pillar_keys, batch_size, self.config.grid)

    def forward(self, points: Tensor, batch_index: Tensor, batch_size: int) -> DetectorOutput:
        canvas = self.bev_features(points, batch_index, batch_size)
        return self.head(self.neck(self.backbone(canvas)))


def build_centerpoint(config: TrainingConfig, *, seed: int | None = None) -> CenterPoint:
    """The default CenterPoint for a config; with `seed`, weights are reproducible and the global
    torch generator is left as it was."""
    if seed is None:
        return _build(config)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _build(config)


def _build(config: TrainingConfig) -> CenterPoint:
    encoder = PillarFeatureNet(config.model.pfn_filters, config.grid, config.model.batchnorm_momentum)
    return CenterPoint(Pillarizer(config.grid), encoder, *build_bev_decoder(config, encoder.out_channels), config)


def build_bev_decoder(config: TrainingConfig, in_channels: int) -> tuple[SecondBackbone, SecondFPN, CenterHead]:
    """The BEV backbone, neck and head of a config over a canvas of `in_channels` (every student shares them)."""
    m = config.model
    backbone = SecondBackbone(in_channels, m.backbone_layers, m.backbone_strides, m.backbone_filters, m.batchnorm_momentum)
    neck = SecondFPN(backbone.out_channels, m.upsample_strides, m.upsample_filters, m.batchnorm_momentum)
    return backbone, neck, CenterHead(neck.out_channels, config.data.task_groups, m)


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
