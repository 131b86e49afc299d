"""CenterHead: a shared conv, then per task group a heatmap branch and the box-code branches.

Per task the head predicts, at every cell of the (H, W) head grid (rows along y, columns along x):
a heatmap logit per class of the group and the 10-value box code of `config.BOX_CODE`
[offset_x, offset_y, z, log_length, log_width, log_height, vx, vy, sin_yaw, cos_yaw].
Each branch (heatmap, offset, z, size, velocity, rotation) has its own convs, as CenterPoint's
SepHead; the heatmap's last bias starts at the named prior (-2.19, probability 0.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from cm3d_pipeline.training.config import ModelConfig

# Box-code branches in code order: (name, channels).
BRANCHES = (("offset", 2), ("z", 1), ("size", 3), ("velocity", 2), ("rotation", 2))


@dataclass
class TaskOutput:
    """One task group's predictions.

    Attributes:
        heatmap: (B, C_task, H, W) logits.
        box: (B, 10, H, W) box code, BOX_CODE order.
    """

    heatmap: Tensor
    box: Tensor


@dataclass
class DetectorOutput:
    """The CenterPoint forward result: one TaskOutput per task group, in config order.

    depth_logits: a camera model in training with `camera.depth_loss_weight` > 0 adds its view
    transform's (Nv, D, fh, fw) depth logits (present cameras in (frame, camera) order) for the
    depth supervision; None otherwise.
    """

    tasks: list[TaskOutput]
    depth_logits: Tensor | None = None


def _branch(in_ch: int, hidden: int, out_ch: int, num_convs: int, kernel: int, momentum: float) -> nn.Sequential:
    modules: list[nn.Module] = []
    ch = in_ch
    for _ in range(num_convs - 1):
        modules += [nn.Conv2d(ch, hidden, kernel, padding=kernel // 2, bias=False),
                    nn.BatchNorm2d(hidden, eps=1e-3, momentum=momentum), nn.ReLU(inplace=True)]
        ch = hidden
    modules.append(nn.Conv2d(ch, out_ch, kernel, padding=kernel // 2, bias=True))
    return nn.Sequential(*modules)


class TaskHead(nn.Module):
    """Heatmap and box-code branches of one task group."""

    def __init__(self, in_channels: int, num_classes: int, config: ModelConfig) -> None:
        super().__init__()
        args = (config.head_channels, config.head_num_convs, config.head_final_kernel, config.batchnorm_momentum)
        self.heatmap = _branch(in_channels, args[0], num_classes, *args[1:])
        nn.init.constant_(self.heatmap[-1].bias, config.heatmap_prior_bias)
        self.branches = nn.ModuleDict({name: _branch(in_channels, args[0], ch, *args[1:]) for name, ch in BRANCHES})
        for branch in self.branches.values():
            for m in branch.modules():
                if isinstance(m, nn.Conv2d):
                    nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                    if m.bias is not None:
                        nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> TaskOutput:
        b = {name: branch(x) for name, branch in self.branches.items()}
        # code order: offset (2), z (1), size (3), velocity (2), rotation (2)
        box = torch.cat([b["offset"], b["z"], b["size"], b["velocity"], b["rotation"]], dim=1)
        return TaskOutput(heatmap=self.heatmap(x), box=box)


class CenterHead(nn.Module):
    """Shared 3x3 conv + one TaskHead per task group.

    Args:
        in_channels: neck output channels.
        task_groups: the classes of each task.
        config: head sizes.
    """

    def __init__(self, in_channels: int, task_groups: tuple[tuple[str, ...], ...], config: ModelConfig) -> None:
        super().__init__()
        c = config.head_shared_channels
        self.shared = nn.Sequential(nn.Conv2d(in_channels, c, 3, padding=1, bias=False),
                                    nn.BatchNorm2d(c, eps=1e-3, momentum=config.batchnorm_momentum), nn.ReLU(inplace=True))
        self.tasks = nn.ModuleList(TaskHead(c, len(group), config) for group in task_groups)
        self.task_groups = task_groups

    def forward(self, x: Tensor) -> DetectorOutput:
        x = self.shared(x)
        return DetectorOutput(tasks=[task(x) for task in self.tasks])
