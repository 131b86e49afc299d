"""Fitting the late-fusion score calibration on held-out scenes (never on the evaluation labels).

The LiDAR-only boxes of the held-out frames are labelled true or false positive against that
frame's ground truth (class-agnostic, BEV centre distance < 2 m), and `fit_calibration` picks
the parameter that best predicts those labels from the boxes' scores.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pyarrow as pa

from cm3d_pipeline.labeling.fusion import CalibrationError, CalibrationMethod, ScoreCalibration, fit_calibration, true_positive_labels


def fit_on_frames(
    frames: Iterable[tuple[pa.Table, pa.Table]], scenes: tuple[str, ...], *, method: CalibrationMethod = "temperature",
    max_distance_m: float = 2.0,
) -> ScoreCalibration:
    """Fit on (LiDAR-only boxes, ground truth) pairs, one per held-out frame.

    Raises:
        CalibrationError: the held-out frames hold no LiDAR-only box.
    """
    scores, labels = [], []
    for boxes, gt in frames:
        scores.append(boxes.column("score").to_numpy())
        labels.append(true_positive_labels(boxes, gt, max_distance_m=max_distance_m))
    if not scores or not sum(len(s) for s in scores):
        raise CalibrationError(f"fit on {list(scenes)}", "the held-out frames have no LiDAR-only boxes to fit on")
    return fit_calibration(np.concatenate(scores), np.concatenate(labels), method=method, fitted_on=scenes)
