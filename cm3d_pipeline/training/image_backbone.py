"""A ResNet-style image backbone and an FPN neck for the camera branch (no torchvision).

`ResNetBackbone` is ResNet's stem (7x7 stride-2 conv, BN, ReLU, 3x3 stride-2 max-pool) and stages
of BasicBlocks, stage i at stride 4 * 2**i (ResNet-18 with channels (64, 128, 256, 512) and
blocks (2, 2, 2, 2)); it returns every stage's map. `ImageFPN` fuses the maps it is given
top-down as BEVFusion's GeneralizedLSSFPN does (upsample the coarser result to the finer map,
concatenate, 1x1 conv, 3x3 conv) and returns one map at the finest input's stride.
`load_image_backbone_weights` fills a backbone from a local state_dict file.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cm3d_pipeline.training.errors import CheckpointError


def _conv_bn(in_ch: int, out_ch: int, kernel: int, stride: int, momentum: float, relu: bool = True) -> nn.Sequential:
    modules: list[nn.Module] = [nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2, bias=False),
                                nn.BatchNorm2d(out_ch, momentum=momentum)]
    if relu:
        modules.append(nn.ReLU(inplace=True))
    return nn.Sequential(*modules)


class BasicBlock(nn.Module):
    """ResNet's BasicBlock: two 3x3 convs with BN, a (projected when the shape changes) shortcut, ReLU."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, bn_momentum: float = 0.1) -> None:
        super().__init__()
        self.conv1 = _conv_bn(in_channels, out_channels, 3, stride, bn_momentum)
        self.conv2 = _conv_bn(out_channels, out_channels, 3, 1, bn_momentum, relu=False)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = _conv_bn(in_channels, out_channels, 1, stride, bn_momentum, relu=False)

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(self.conv2(self.conv1(x)) + self.shortcut(x))


class ResNetBackbone(nn.Module):
    """Stem + BasicBlock stages; the first stage keeps the stem's stride 4, each later one halves.

    Args:
        stage_channels: output channels of each stage (the stem outputs the first).
        stage_blocks: BasicBlocks per stage.
        bn_momentum: BatchNorm running-statistics momentum.

    Forward: (N, 3, H, W) float images -> list of (N, stage_channels[i], ~H / s_i, ~W / s_i)
    maps, s_i = `out_strides[i]` (exactly H / s_i where s_i divides H).
    """

    def __init__(self, stage_channels: tuple[int, ...], stage_blocks: tuple[int, ...], bn_momentum: float = 0.1) -> None:
        super().__init__()
        if len(stage_channels) != len(stage_blocks) or not stage_channels:
            raise ValueError(f"stage_channels {stage_channels} and stage_blocks {stage_blocks} need one entry per stage")
        self.stem = nn.Sequential(_conv_bn(3, stage_channels[0], 7, 2, bn_momentum), nn.MaxPool2d(3, stride=2, padding=1))
        stages = []
        in_ch = stage_channels[0]
        for i, (out_ch, blocks) in enumerate(zip(stage_channels, stage_blocks)):
            stride = 1 if i == 0 else 2
            layers = [BasicBlock(in_ch, out_ch, stride, bn_momentum)]
            layers += [BasicBlock(out_ch, out_ch, 1, bn_momentum) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*layers))
            in_ch = out_ch
        self.stages = nn.ModuleList(stages)
        self.out_channels = tuple(stage_channels)
        self.out_strides = tuple(4 * 2 ** i for i in range(len(stage_channels)))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, images: Tensor) -> list[Tensor]:
        x = self.stem(images)
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        return outs


class ImageFPN(nn.Module):
    """Top-down fusion of multi-scale maps into one map at the finest input's stride.

    Args:
        in_channels: channels of each input map, finest first (strides increasing).
        out_channels: channels of the output (and of every intermediate fused map).
        bn_momentum: BatchNorm running-statistics momentum.

    Forward: list of maps, finest first -> (N, out_channels, h_0, w_0).
    """

    def __init__(self, in_channels: tuple[int, ...], out_channels: int, bn_momentum: float = 0.1) -> None:
        super().__init__()
        if len(in_channels) < 2:
            raise ValueError(f"ImageFPN fuses two or more maps, got channels {in_channels}")
        laterals, outputs = [], []
        for i in range(len(in_channels) - 1):
            above = in_channels[i + 1] if i == len(in_channels) - 2 else out_channels
            laterals.append(_conv_bn(in_channels[i] + above, out_channels, 1, 1, bn_momentum))
            outputs.append(_conv_bn(out_channels, out_channels, 3, 1, bn_momentum))
        self.laterals = nn.ModuleList(laterals)
        self.outputs = nn.ModuleList(outputs)
        self.out_channels = out_channels

    def forward(self, features: list[Tensor]) -> Tensor:
        x = features[-1]
        for i in reversed(range(len(features) - 1)):
            finer = features[i]
            # size=, not scale_factor=: a stage of odd size (11 -> 6) maps back exactly
            x = F.interpolate(x, size=finer.shape[-2:], mode="bilinear", align_corners=False)
            x = self.outputs[i](self.laterals[i](torch.cat([finer, x], dim=1)))
        return x


def load_image_backbone_weights(backbone: nn.Module, path: str | Path) -> None:
    """Fill `backbone` from a torch file holding a state_dict with exactly its own keys.

    The file is what `torch.save(backbone.state_dict(), path)` writes for a backbone of the same
    sizes: keys as `backbone.state_dict()` names them (e.g. `stem.0.0.weight`,
    `stages.1.0.conv1.0.weight`, BatchNorm buffers included), tensors of the same shapes. It is
    read with `weights_only=True` onto the CPU.

    Raises:
        CheckpointError: naming the file and the first missing key, unexpected key or shape
            mismatch (or why the file cannot be read).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such file (image backbone weights)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a bad file; name the file, keep the cause
        first_line = (str(exc).strip().splitlines() or [""])[0]  # torch's messages run over many lines
        raise CheckpointError(path, f"not a readable torch file ({type(exc).__name__}: {first_line})") from exc
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise CheckpointError(path, "expected a state_dict (a dict of tensor names to tensors) of the image backbone")
    problem = _state_dict_mismatch(backbone.state_dict(), state)
    if problem:
        raise CheckpointError(path, f"does not fit the image backbone: {problem}")
    backbone.load_state_dict(state, strict=True)


def _state_dict_mismatch(expected: dict[str, Tensor], found: dict[str, Tensor]) -> str | None:
    """What first differs between two state_dicts (key order of `expected`), or None."""
    missing = [k for k in expected if k not in found]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        return f"missing key {missing[0]!r}{more}"
    unexpected = [k for k in found if k not in expected]
    if unexpected:
        more = f" (and {len(unexpected) - 1} more)" if len(unexpected) > 1 else ""
        return f"unexpected key {unexpected[0]!r}{more}"
    for key, value in expected.items():
        if tuple(found[key].shape) != tuple(value.shape):
            return f"key {key!r} has shape {tuple(found[key].shape)}, the backbone's is {tuple(value.shape)}"
    return None
