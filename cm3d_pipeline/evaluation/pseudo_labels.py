"""Evaluating box tables (pseudo-labels, detector outputs) against ground-truth tables.

The assets hold boxes as BOX_SCHEMA tables; this converts them at the edge to the nuScenes
formats and runs the same evaluator as `cm3d eval`, so the numbers are the devkit's. It also
draws the precision-recall curves as a PNG (OpenCV, no plotting library) for the Dagster UI.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import pyarrow as pa

from cm3d_pipeline.classes import AGNOSTIC_CLASS, CLASSES
from cm3d_pipeline.evaluation.loaders import parse_ground_truth, parse_predictions
from cm3d_pipeline.evaluation.results_json import SampleRecord, boxes_to_ground_truth, boxes_to_results, finite_velocities
from cm3d_pipeline.evaluation.runner import EvaluationReport, Protocol, evaluate


def samples_from_manifest(manifest: dict) -> list[SampleRecord]:
    """One SampleRecord per keyframe of a scene_manifest (token, frame, time, ego position).

    Raises:
        ValueError: the manifest has no ego positions (a log written before they were recorded).
    """
    out = []
    for i, (token, t, ego) in enumerate(zip(manifest["keyframe_tokens"], manifest["keyframe_timestamps_ns"],
                                            manifest["keyframe_ego_translation"])):
        if ego is None:
            raise ValueError(f"scene {manifest['scene']}: keyframe {i} has no ego position; re-import the log")
        out.append(SampleRecord(token=token, scene=manifest["scene"], frame=i, timestamp_ns=int(t), ego_translation=tuple(ego)))
    return out


def evaluate_box_tables(
    pred: pa.Table, gt: pa.Table, samples: Sequence[SampleRecord], *, protocol: Protocol = "nuscenes",
    max_range: float | None = None,
) -> EvaluationReport:
    """Evaluate predicted boxes against ground truth, both BOX_SCHEMA tables in the global frame.

    Every sample is evaluated, with no boxes where a table has none. Ground-truth velocities
    may be NaN (as in nuScenes); predicted NaN velocities are written as 0. `max_range` (metres)
    also drops boxes farther from the ego, as `cm3d eval --max-range`.
    """
    pred = finite_velocities(pred)
    gt_loaded = parse_ground_truth(boxes_to_ground_truth(gt, samples), source="ground-truth table")
    pred_loaded = parse_predictions(boxes_to_results(pred, samples), source="prediction table")
    return evaluate(gt_loaded, pred_loaded, protocol=protocol, source="prediction table", max_range=max_range)


_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def pr_curve_png(report: EvaluationReport, threshold_m: float = 2.0, size: tuple[int, int] = (520, 360)) -> bytes:
    """PNG of precision vs recall per class at one distance threshold (classes with GT only)."""
    width, height = size
    left, right, top, bottom = 50, 150, 20, 40
    img = np.full((height, width, 3), 255, np.uint8)
    x0, y0, x1, y1 = left, height - bottom, width - right, top
    cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
    for v in (0.0, 0.5, 1.0):
        cv2.putText(img, f"{v:.1f}", (x0 + int(v * (x1 - x0)) - 10, y0 + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(img, f"{v:.1f}", (5, y0 - int(v * (y0 - y1)) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, f"recall (match < {threshold_m:g} m)", (x0 + 40, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(img, "precision", (x0 + 4, y1 + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    curves = report.curves or {}
    aps = getattr(report.metrics, "label_aps", {})
    row = 0
    for k, name in enumerate(CLASSES + (AGNOSTIC_CLASS,)):
        curve = curves.get((name, threshold_m))
        if curve is None or not np.any(curve.confidence):
            continue
        colour = _COLOURS[k % len(_COLOURS)]
        pts = np.stack([x0 + curve.recall * (x1 - x0), y0 - curve.precision * (y0 - y1)], 1)
        keep = curve.confidence > 0
        cv2.polylines(img, [pts[keep].astype(np.int32)], False, colour, 2, cv2.LINE_AA)
        ap = aps.get(name, {}).get(threshold_m, float("nan"))
        cv2.putText(img, f"{name} {ap:.2f}", (x1 + 8, y1 + 14 + 16 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.42, colour, 1, cv2.LINE_AA)
        row += 1
    ok, png = cv2.imencode(".png", img[:, :, ::-1])
    return png.tobytes()
