"""CenterPoint's losses: CornerNet focal loss on heatmaps + weighted L1 on box codes.

Per task: heatmap loss = focal sum / max(1, positives); box loss = sum over code entries of
weight_k x (L1 sum of entry k over object slots / (objects + 1e-4)); total = sum over tasks of
heatmap + regression_weight x box. Sums and counts are kept apart so that several processes
can normalise by the counts of the global batch (`count_reducer`), which makes a distributed
step equal to one process's step over the same frames.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from cm3d_pipeline.training.config import LossConfig
from cm3d_pipeline.training.head import DetectorOutput
from cm3d_pipeline.training.targets import TaskTargets

# Named groups of box-code entries reported as separate loss terms.
CODE_TERMS = {"offset": (0, 2), "z": (2, 3), "size": (3, 6), "velocity": (6, 8), "rotation": (8, 10)}
LOSS_TERMS = ("loss", "heatmap") + tuple(CODE_TERMS) + ("depth",)
_PROB_CLAMP = 1e-4


def focal_loss_sum(logits: Tensor, target: Tensor, alpha: float = 2.0, beta: float = 4.0) -> tuple[Tensor, Tensor]:
    """CornerNet focal loss, summed, and the number of positives (cells where target == 1).

    Args:
        logits: (B, C, H, W) heatmap logits.
        target: (B, C, H, W) Gaussian heatmap in [0, 1].
    """
    prob = torch.sigmoid(logits.float()).clamp(_PROB_CLAMP, 1 - _PROB_CLAMP)
    pos = target.eq(1).float()
    neg_weight = torch.pow(1 - target, beta)
    pos_loss = torch.log(prob) * torch.pow(1 - prob, alpha) * pos
    neg_loss = torch.log(1 - prob) * torch.pow(prob, alpha) * neg_weight * (1 - pos)
    return -(pos_loss.sum() + neg_loss.sum()), pos.sum()


def box_l1_sum(box: Tensor, targets: TaskTargets) -> tuple[Tensor, Tensor]:
    """Per code entry, the L1 error summed over object slots, and the number of objects.

    Args:
        box: (B, 10, H, W) predicted box codes.
        targets: batched TaskTargets (index, mask (B, K), box (B, K, 10)).

    Returns:
        ((10,) sums, scalar count).
    """
    B, D = box.shape[:2]
    pred = box.float().view(B, D, -1).gather(2, targets.index[:, None, :].expand(-1, D, -1)).transpose(1, 2)
    mask = targets.mask.float()[..., None]
    err = (pred - targets.box).abs() * mask
    return err.sum(dim=(0, 1)), targets.mask.sum().float()


def centerpoint_loss(
    output: DetectorOutput,
    targets: list[TaskTargets],
    config: LossConfig,
    count_reducer: Callable[[Tensor], Tensor] | None = None,
) -> dict[str, Tensor]:
    """The training loss and its named terms (summed over tasks).

    Args:
        output: the model's forward result.
        targets: batched targets, one per task, same order.
        config: focal exponents, regression weight, code weights.
        count_reducer: maps a tensor of this process's counts to the global counts (a sum
            over processes); None for one process.

    Returns:
        {"loss": total, "heatmap": ..., "offset", "z", "size", "velocity", "rotation": weighted
        box terms before the regression weight}; every value a scalar tensor.
    """
    sums, counts = [], []
    for task, target in zip(output.tasks, targets):
        focal, num_pos = focal_loss_sum(task.heatmap, target.heatmap, config.focal_alpha, config.focal_beta)
        l1, num_obj = box_l1_sum(task.box, target)
        sums.append((focal, l1))
        counts.append(torch.stack([num_pos, num_obj]))
    count = torch.stack(counts)  # (T, 2)
    if count_reducer is not None:
        count = count_reducer(count.detach())
    weights = torch.tensor(config.code_weights, dtype=torch.float32, device=count.device)
    terms = {name: count.new_zeros(()) for name in LOSS_TERMS}
    for (focal, l1), (num_pos, num_obj) in zip(sums, count):
        terms["heatmap"] = terms["heatmap"] + focal / num_pos.clamp(min=1)
        per_entry = l1 / (num_obj + 1e-4) * weights
        for name, (a, b) in CODE_TERMS.items():
            terms[name] = terms[name] + per_entry[a:b].sum()
    box_total = sum(terms[name] for name in CODE_TERMS)
    terms["loss"] = terms["heatmap"] + config.regression_weight * box_total
    return terms


def depth_loss(depth_logits: Tensor, target_bins: Tensor) -> Tensor:
    """Mean cross-entropy of the depth logits (Nv, D, fh, fw) against the target bins (Nv, fh, fw),
    over the cells that have one (target >= 0); 0 when none has."""
    seen = target_bins >= 0
    if not bool(seen.any()):
        return depth_logits.sum() * 0.0
    logits = depth_logits.float().permute(0, 2, 3, 1)[seen]  # (M, D)
    return torch.nn.functional.cross_entropy(logits, target_bins[seen])
