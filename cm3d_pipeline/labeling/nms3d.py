"""Cross-camera 3D NMS: per-class circle NMS on BEV centre distance (CenterPoint's radii).

Neighbouring cameras overlap, so one object is often lifted twice; METHOD.md section 2 gives the
per-class thresholds in squared metres (car 4, ..., pedestrian 0.175).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray


def circle_nms_indices(xy: NDArray, scores: NDArray, threshold_m2: float) -> NDArray:
    """Indices kept by greedy circle NMS, in descending score order.

    A box is dropped when a kept, higher-scored box has a squared BEV centre distance strictly
    below threshold_m2. Equal scores keep the earlier row (stable sort).

    Args:
        xy: (B, 2) centres, metres, any one frame.
        scores: (B,) confidences.
        threshold_m2: squared-metre radius.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    if len(order) == 0:
        return order
    p = xy[order]
    d2 = ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):  # one step per box (B is tens), not per point
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= d2[i] < threshold_m2
    return order[np.asarray(keep, dtype=np.int64)]


def nms_3d(boxes: pa.Table, thresholds_m2: Mapping[str, float]) -> pa.Table:
    """Circle NMS per class of a BOX_SCHEMA table; returns kept rows in their original order.

    Classes without a threshold are kept unchanged.
    """
    if boxes.num_rows == 0:
        return boxes
    classes = np.asarray(boxes.column("class").to_pylist(), dtype=object)
    xy = np.stack([boxes.column("x").to_numpy(), boxes.column("y").to_numpy()], axis=1)
    scores = boxes.column("score").to_numpy()
    keep = []
    for name in dict.fromkeys(classes.tolist()):
        rows = np.flatnonzero(classes == name)
        if name not in thresholds_m2:
            keep.append(rows)
            continue
        keep.append(rows[circle_nms_indices(xy[rows], scores[rows], float(thresholds_m2[name]))])
    return boxes.take(pa.array(np.sort(np.concatenate(keep))))
