"""Conversion between `BOX_SCHEMA` tables and the nuScenes results / ground-truth JSON formats.

The edge of the internal box convention (METHOD.md section 5): JSON sizes are [w, l, h] and
rotations scalar-first quaternions [w, x, y, z] of the yaw; the table has length along the
heading, width, height and yaw; barriers turn a quarter between cm3d's way round and nuScenes'
(boxes.barriers_to_nuscenes / barriers_from_nuscenes). Every sample given is written, with an empty list when it has no
boxes, because the protocol needs every evaluated sample present. Columns the JSON formats do not
carry (`source`, `track_id`, `heading_source`) are not written; reading fills them with defaults.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cm3d_pipeline.atomic import atomic_write_json
from cm3d_pipeline.boxes import barriers_from_nuscenes, barriers_to_nuscenes, boxes_table
from cm3d_pipeline.evaluation.errors import EvaluationInputError
from cm3d_pipeline.evaluation.loaders import parse_ground_truth, parse_predictions


@dataclass(frozen=True)
class SampleRecord:
    """One evaluated sample (a keyframe) and the names it has on both sides of the conversion.

    Attributes:
        token: The sample token used as key in the JSON files.
        scene: Scene name (the table's `scene` column).
        frame: Keyframe index (the table's `frame` column).
        timestamp_ns: Keyframe LiDAR timestamp, ns (the table's `timestamp` column).
        ego_translation: Ego position [x, y, z] at the keyframe, global frame, metres
            (written into ground-truth files; range filtering measures from it).
    """

    token: str
    scene: str
    frame: int
    timestamp_ns: int = 0
    ego_translation: tuple[float, float, float] = (0.0, 0.0, 0.0)


def boxes_to_results(
    boxes: pa.Table, samples: Sequence[SampleRecord], *, meta: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """A nuScenes results document (predictions) from a `BOX_SCHEMA` table.

    Args:
        boxes: Boxes in the global frame; each row's (scene, frame) must be one of `samples`.
        samples: The samples to write, in order; samples without boxes get empty lists.
        meta: The results file's `meta` object (default: empty; the devkit only copies it).

    Raises:
        EvaluationInputError: a row belongs to no sample, or a value is invalid in the format.
    """
    results = _results(boxes, samples, ground_truth=False)
    doc = {"meta": dict(meta or {}), "results": results}
    parse_predictions(doc, source="boxes_to_results output")
    return doc


def boxes_to_ground_truth(boxes: pa.Table, samples: Sequence[SampleRecord]) -> dict[str, Any]:
    """A ground-truth document: results plus `num_pts` and ego positions (per box and per sample).

    `num_pts` comes from the `num_points` column (-1 = unknown, kept by the point filter).
    NaN velocities (unknown) are written as null.
    """
    doc = {
        "results": _results(boxes, samples, ground_truth=True),
        "ego_translation": {s.token: [float(v) for v in s.ego_translation] for s in samples},
        "meta": {},
    }
    parse_ground_truth(doc, source="boxes_to_ground_truth output")
    return doc


def results_to_boxes(
    doc: Mapping[str, Any],
    samples: Sequence[SampleRecord] | None = None,
    *,
    ground_truth: bool = False,
    source: str = "",
) -> pa.Table:
    """A `BOX_SCHEMA` table from a results or ground-truth document (validated first).

    Args:
        doc: The parsed JSON document.
        samples: Token -> scene/frame/timestamp; without it, `scene` is the token, `frame` -1.
        ground_truth: Parse as ground truth (needs the top-level `ego_translation`).
        source: Value of the `source` column.

    Raises:
        EvaluationInputError: the document is invalid, or a token is not in `samples`.
    """
    loaded = parse_ground_truth(doc) if ground_truth else parse_predictions(doc)
    b = loaded.boxes
    by_token = {s.token: s for s in samples} if samples is not None else None
    records = []
    for token in b.sample_tokens:
        if by_token is None:
            records.append(SampleRecord(token, token, -1))
        elif token in by_token:
            records.append(by_token[token])
        else:
            raise EvaluationInputError("results", "sample token has no SampleRecord", sample_token=token)
    rec = [records[i] for i in b.sample_index.tolist()]
    length, width, yaw = barriers_from_nuscenes(b.detection_name.tolist(), b.size_wlh[:, 1], b.size_wlh[:, 0], b.yaw)
    return boxes_table({
        "scene": [r.scene for r in rec], "frame": [r.frame for r in rec], "timestamp": [r.timestamp_ns for r in rec],
        "class": b.detection_name.tolist(), "score": b.detection_score,
        "x": b.translation[:, 0], "y": b.translation[:, 1], "z": b.translation[:, 2],
        "length": length, "width": width, "height": b.size_wlh[:, 2], "yaw": yaw,
        "vx": b.velocity[:, 0], "vy": b.velocity[:, 1], "source": source, "num_points": b.num_pts,
        "attribute": b.attribute_name.tolist(),
    })


def finite_velocities(boxes: pa.Table) -> pa.Table:
    """The table with NaN or null vx/vy set to 0: predictions must have finite velocities."""
    for name in ("vx", "vy"):
        column = boxes.column(name)
        fixed = pc.fill_null(pc.if_else(pc.is_nan(column), 0.0, column), 0.0)
        boxes = boxes.set_column(boxes.schema.get_field_index(name), name, fixed)
    return boxes


def write_json_atomic(path: str | Path, doc: Any) -> None:
    """Write JSON to `path` atomically (cm3d_pipeline.atomic). NaN is not allowed (write None instead)."""
    atomic_write_json(path, doc)


def _results(boxes: pa.Table, samples: Sequence[SampleRecord], *, ground_truth: bool) -> dict[str, list]:
    cols = boxes.to_pydict()
    n = boxes.num_rows
    position = {(s.scene, int(s.frame)): i for i, s in enumerate(samples)}
    owner = [position.get((sc, fr), -1) for sc, fr in zip(cols["scene"], cols["frame"])]
    if -1 in owner:
        r = owner.index(-1)
        raise EvaluationInputError(
            "boxes table", f"row {r} (scene {cols['scene'][r]!r}, frame {cols['frame'][r]}) belongs to no given sample"
        )
    cols["length"], cols["width"], yaw = (a.tolist() for a in barriers_to_nuscenes(cols["class"], cols["length"], cols["width"], cols["yaw"]))
    half = np.asarray(yaw, dtype=np.float64) / 2 if n else np.zeros(0)
    qw, qz = np.cos(half).tolist(), np.sin(half).tolist()
    results: dict[str, list] = {s.token: [] for s in samples}
    for r in range(n):
        sample = samples[owner[r]]
        box = {
            "sample_token": sample.token,
            "translation": [cols["x"][r], cols["y"][r], cols["z"][r]],
            "size": [cols["width"][r], cols["length"][r], cols["height"][r]],
            "rotation": [qw[r], 0.0, 0.0, qz[r]],
            "velocity": [_nan_to_none(cols["vx"][r]), _nan_to_none(cols["vy"][r])],
            "detection_name": cols["class"][r],
            "detection_score": cols["score"][r],
            "attribute_name": cols["attribute"][r] or "",
        }
        if ground_truth:
            box["num_pts"] = int(cols["num_points"][r])
            box["ego_translation"] = [float(v) for v in sample.ego_translation]
        results[sample.token].append(box)
    return results


def _nan_to_none(value: float | None) -> float | None:
    return None if value is None or math.isnan(value) else value

