"""The SECOND-style 2D backbone and its FPN neck over the BEV canvas (PointPillars / CenterPoint)."""

from __future__ import annotations

import torch
from torch import Tensor, nn


def _conv_bn_relu(in_ch: int, out_ch: int, momentum: float, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(out_ch, eps=1e-3, momentum=momentum), nn.ReLU(inplace=True)]


class SecondBackbone(nn.Module):
    """Blocks of a strided 3x3 conv followed by `layers[i]` 3x3 convs, each BN + ReLU.

    Args:
        in_channels: BEV canvas channels.
        layers, strides, filters: per block.
        bn_momentum: BatchNorm running-statistics momentum.

    Forward: (B, C, H, W) -> list of block outputs, block i at stride prod(strides[:i+1]).
    """

    def __init__(self, in_channels: int, layers: tuple[int, ...], strides: tuple[int, ...], filters: tuple[int, ...],
                 bn_momentum: float = 0.01) -> None:
        super().__init__()
        blocks = []
        in_ch = in_channels
        for n, stride, out_ch in zip(layers, strides, filters):
            modules = _conv_bn_relu(in_ch, out_ch, bn_momentum, stride)
            for _ in range(n):
                modules += _conv_bn_relu(out_ch, out_ch, bn_momentum)
            blocks.append(nn.Sequential(*modules))
            in_ch = out_ch
        self.blocks = nn.ModuleList(blocks)
        self.out_channels = tuple(filters)

    def forward(self, x: Tensor) -> list[Tensor]:
        outs = []
        for block in self.blocks:
            x = block(x)
            outs.append(x)
        return outs


class SecondFPN(nn.Module):
    """Resamples every block output to the head stride and concatenates them.

    A factor >= 1 is a transposed conv (upsampling), a factor < 1 a strided conv (the official
    0.5 for the first block).

    Args:
        in_channels: channels of each block output.
        factors: resampling factor per block.
        filters: output channels per block.
        bn_momentum: BatchNorm running-statistics momentum.
    """

    def __init__(self, in_channels: tuple[int, ...], factors: tuple[float, ...], filters: tuple[int, ...],
                 bn_momentum: float = 0.01) -> None:
        super().__init__()
        deblocks = []
        for in_ch, factor, out_ch in zip(in_channels, factors, filters):
            if factor >= 1:
                k = int(round(factor))
                conv: nn.Module = nn.ConvTranspose2d(in_ch, out_ch, k, stride=k, bias=False)
            else:
                k = int(round(1 / factor))
                conv = nn.Conv2d(in_ch, out_ch, k, stride=k, bias=False)
            deblocks.append(nn.Sequential(conv, nn.BatchNorm2d(out_ch, eps=1e-3, momentum=bn_momentum), nn.ReLU(inplace=True)))
        self.deblocks = nn.ModuleList(deblocks)
        self.out_channels = sum(filters)

    def forward(self, features: list[Tensor]) -> Tensor:
        return torch.cat([deblock(x) for deblock, x in zip(self.deblocks, features)], dim=1)
