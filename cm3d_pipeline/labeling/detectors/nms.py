"""Axis-aligned 2D box IoU and class-wise non-maximum suppression (numpy, pixel boxes)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray


def box_iou(a: NDArray, b: NDArray) -> NDArray:
    """Pairwise IoU of boxes.

    Args:
        a: (N, 4) float [x1, y1, x2, y2] pixels.
        b: (M, 4) float, same convention.

    Returns:
        (N, M) float64 IoU in [0, 1]; 0 where both boxes have zero area.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    x1 = np.maximum(a[:, None, 0], b[None, :, 0])
    y1 = np.maximum(a[:, None, 1], b[None, :, 1])
    x2 = np.minimum(a[:, None, 2], b[None, :, 2])
    y2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def nms(boxes: NDArray, scores: NDArray, iou_threshold: float) -> NDArray:
    """Greedy NMS: indices of kept boxes, highest score first.

    A box is dropped when its IoU with an already kept box is strictly above `iou_threshold`.
    Ties in score keep the earlier box (stable sort).

    Args:
        boxes: (N, 4) float pixels.
        scores: (N,) float.
        iou_threshold: in [0, 1].

    Returns:
        (K,) int64 indices into `boxes`.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    if len(order) == 0:
        return np.zeros(0, dtype=np.int64)
    iou = box_iou(boxes, boxes)
    suppressed = np.zeros(len(boxes), dtype=bool)
    keep = []
    for i in order:
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= iou[i] > iou_threshold
    return np.asarray(keep, dtype=np.int64)


def classwise_nms(boxes: NDArray, scores: NDArray, classes: Sequence[str], iou_threshold: float) -> NDArray:
    """NMS run separately per class label (after synonyms are mapped to classes).

    Returns:
        (K,) int64 indices of the kept boxes, sorted by descending score.
    """
    labels = np.asarray(list(classes), dtype=object)
    scores = np.asarray(scores, dtype=np.float64)
    kept = [np.flatnonzero(labels == c)[nms(np.asarray(boxes)[labels == c], scores[labels == c], iou_threshold)]
            for c in dict.fromkeys(labels.tolist())]
    if not kept:
        return np.zeros(0, dtype=np.int64)
    idx = np.concatenate(kept)
    return idx[np.argsort(-scores[idx], kind="stable")]
