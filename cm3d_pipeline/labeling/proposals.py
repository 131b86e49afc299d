"""LiDAR proposals: LiDAR-only boxes no camera box explains, kept as labels and classed by shape.

Late fusion (METHOD.md) drops the LiDAR-only boxes that match no CM3D box, so every object the
2D detector misses is lost. Here such a box is kept when its size is close to one class's shape
prior: the class with the smallest mean |log(size / prior)| over length, width and height
(length and width compared as the longer and shorter side, since a LiDAR rectangle does not know
which is which). Its score is the calibrated LiDAR score times `proposal_score_scale`, so
proposals rank below camera-backed boxes and can add recall without pushing true positives
down the precision-recall curve.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from cm3d_pipeline.boxes import with_columns
from cm3d_pipeline.labeling.priors import ShapePriors

PROPOSAL_SOURCE = "lidar_proposal"


def classify_by_shape(lwh: NDArray, priors: ShapePriors) -> tuple[list[str], NDArray]:
    """The nearest class of each (B, 3) length, width, height and its mean |log size ratio|."""
    names = list(priors.wlh_m)
    table = priors.lwh(names)  # (C, 3)
    size = np.asarray(lwh, dtype=np.float64).reshape(-1, 3)
    mine = np.stack([np.maximum(size[:, 0], size[:, 1]), np.minimum(size[:, 0], size[:, 1]), size[:, 2]], 1)
    theirs = np.stack([np.maximum(table[:, 0], table[:, 1]), np.minimum(table[:, 0], table[:, 1]), table[:, 2]], 1)
    error = np.abs(np.log(np.maximum(mine[:, None, :], 1e-3) / theirs[None, :, :])).mean(axis=2)  # (B, C)
    best = error.argmin(axis=1) if len(names) else np.zeros(len(size), np.int64)
    return [names[i] for i in best], error[np.arange(len(size)), best] if len(size) else np.zeros(0)


def proposals_from_lidar(boxes: pa.Table, scores: NDArray, priors: ShapePriors, *, max_size_error: float,
                         score_scale: float) -> pa.Table:
    """LiDAR-only boxes (BOX_SCHEMA) classed by shape; those near no prior are left out.

    Args:
        boxes: the unmatched LiDAR-only boxes.
        scores: (B,) their calibrated scores.
        max_size_error: keep a box if its mean |log(size / prior)| is at most this.
        score_scale: factor on the kept boxes' scores.
    """
    if boxes.num_rows == 0:
        return boxes
    lwh = np.stack([boxes.column(c).to_numpy() for c in ("length", "width", "height")], 1)
    classes, error = classify_by_shape(lwh, priors)
    keep = np.flatnonzero(error <= max_size_error)
    return with_columns(boxes.take(pa.array(keep)), {"class": [classes[i] for i in keep],
                                                     "score": np.asarray(scores)[keep] * score_scale,
                                                     "source": [PROPOSAL_SOURCE] * len(keep)})
