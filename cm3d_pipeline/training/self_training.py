"""The self-training rule: a teacher's confident detections merged with the frame's pseudo-labels.

For a train frame without ground truth, the labels of the next round are
1. every teacher detection with score >= `score_threshold` (0.5: the fine-tuned teacher has seen
   real labels, so where it is confident it beats the zero-shot pseudo-labels), and
2. every pseudo-label that no kept detection of the same class covers (BEV centre distance
   below the class's circle-NMS radius): objects the teacher missed keep their pseudo-label.
A frame with ground truth (in the label budget) keeps its ground truth. The student starts from
its teacher's weights (assets/self_training.py). Measured against the alternatives (student from
the pre-trained model or from scratch, threshold 0.3, per-class thresholds fitted on the labelled
frames, teacher detections alone, a last fine-tune on the budget) by bench/study_self_training.py;
docs/training.md has the table.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cm3d_pipeline.labeling.config import NMS_THRESHOLDS_M2

DEFAULT_SCORE_THRESHOLD = 0.5  # 0.3 until 2026-12-24: bench/results/self_training_rules_ci_seed0.json


def merge_self_training_labels(
    predictions: pa.Table, pseudo_labels: pa.Table, *, score_threshold: float = DEFAULT_SCORE_THRESHOLD,
    radii_m2: Mapping[str, float] = NMS_THRESHOLDS_M2,
) -> pa.Table:
    """One frame's self-training labels (BOX_SCHEMA, global frame); see the module docstring.

    Both tables belong to the same frame. Classes without a radius never cover a pseudo-label.
    """
    kept = predictions.filter(pc.greater_equal(predictions.column("score"), score_threshold)) if predictions.num_rows else predictions
    if pseudo_labels.num_rows == 0:
        return kept
    if kept.num_rows == 0:
        return pseudo_labels.cast(kept.schema) if pseudo_labels.schema != kept.schema else pseudo_labels
    kxy = np.stack([kept.column("x").to_numpy(), kept.column("y").to_numpy()], 1)
    pxy = np.stack([pseudo_labels.column("x").to_numpy(), pseudo_labels.column("y").to_numpy()], 1)
    kcls = np.asarray(kept.column("class").to_pylist(), dtype=object)
    pcls = np.asarray(pseudo_labels.column("class").to_pylist(), dtype=object)
    d2 = ((pxy[:, None, :] - kxy[None, :, :]) ** 2).sum(-1)  # (pseudo, kept): tens x tens per frame
    radius = np.array([radii_m2.get(c, -1.0) for c in pcls])
    covered = ((d2 < radius[:, None]) & (pcls[:, None] == kcls[None, :])).any(axis=1)
    rest = pseudo_labels.filter(pa.array(~covered))
    return pa.concat_tables([kept, rest.cast(kept.schema)])
