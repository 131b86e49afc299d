"""Helpers of the export tests: pseudo-labels made from ground truth, a log's ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from cm3d_pipeline.boxes import boxes_table
from cm3d_pipeline.sensors.reader import SceneLog


def noisy_boxes(gt: pa.Table, seed: int = 0) -> pa.Table:
    """Pseudo-labels made from ground truth: jittered centres, a score, NaN velocities, cm3d columns."""
    rng = np.random.default_rng(seed)
    n = gt.num_rows
    cols = gt.to_pydict()
    return boxes_table({
        **{k: cols[k] for k in ("scene", "frame", "timestamp", "class", "length", "width", "height", "attribute")},
        "x": np.asarray(cols["x"]) + rng.normal(0, 0.2, n), "y": np.asarray(cols["y"]) + rng.normal(0, 0.2, n),
        "z": np.asarray(cols["z"]), "yaw": np.asarray(cols["yaw"]) + rng.normal(0, 0.05, n),
        "score": rng.uniform(0.3, 1.0, n), "vx": np.full(n, np.nan), "vy": np.full(n, np.nan),
        "source": "cm3d", "heading_source": "lane", "num_points": rng.integers(0, 50, n), "track_id": "",
    })


def log_ground_truth(path: Path) -> pa.Table:
    """All ground-truth boxes of a log, keyframe order."""
    with SceneLog(path) as log:
        return pa.concat_tables([log.keyframe(i).annotations for i in range(log.num_keyframes)])
