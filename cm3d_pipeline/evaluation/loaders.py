"""Read nuScenes results JSON (predictions) and the ground-truth JSON into validated `BoxSet`s.

Formats (docs/evaluation.md has the full description):

- Predictions: `{"results": {sample_token: [box, ...]}, "meta": {...}}`, each box with
  `translation` [x, y, z], `size` [w, l, h] (> 0), `rotation` [w, x, y, z] (non-zero),
  `velocity` [vx, vy], `detection_name`, `detection_score`, `attribute_name` ("" for none);
  optional `sample_token` (must equal the key) and `num_pts`.
- Ground truth: the same, plus per box `num_pts` (int; -1 unknown) and optionally
  `ego_translation`, and a top-level `"ego_translation": {sample_token: [x, y, z]}`, the
  ego position of every sample in the global frame. Ground-truth velocities may be NaN or null
  (unknown, as in the nuScenes database); `detection_score` is optional.

Validation is vectorised: fields are gathered into arrays in one pass and checked with numpy;
only when a check fails does a per-box scan run, to name the sample, box and field at fault.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.classes import AGNOSTIC_CLASS, CLASSES
from cm3d_pipeline.evaluation.boxset import BoxSet, yaw_from_quaternions
from cm3d_pipeline.evaluation.config import ATTRIBUTE_NAMES
from cm3d_pipeline.evaluation.errors import EvaluationInputError
from cm3d_pipeline.storage import as_path, open_for_reading

EGO_TOLERANCE_M = 1e-6  # per-box ego_translation must equal the sample's to this tolerance


@dataclass(frozen=True)
class LoadedBoxes:
    """A parsed file: its boxes, its `meta` object and (ground truth) the ego positions."""

    boxes: BoxSet
    meta: dict[str, Any] = field(default_factory=dict)
    ego_positions: dict[str, NDArray[np.float64]] = field(default_factory=dict)


def read_json(path: str | Path) -> Any:
    """Parse a JSON file; errors name the file (and line and column for syntax errors)."""
    try:
        with open_for_reading(as_path(path)) as f:
            return json.loads(f.read().decode("utf-8"))
    except FileNotFoundError:
        raise EvaluationInputError(path, "file not found") from None
    except json.JSONDecodeError as exc:
        raise EvaluationInputError(path, f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise EvaluationInputError(path, f"cannot read: {exc}") from None


def load_predictions(path: str | Path) -> LoadedBoxes:
    """Read and validate a nuScenes results JSON file."""
    return parse_predictions(read_json(path), source=str(path))


def load_ground_truth(path: str | Path) -> LoadedBoxes:
    """Read and validate a ground-truth JSON file."""
    return parse_ground_truth(read_json(path), source=str(path))


def parse_predictions(doc: Any, *, source: str = "predictions") -> LoadedBoxes:
    """Validate a parsed results document; see the module docstring for the format."""
    results, meta = _results_and_meta(doc, source)
    boxes = _Parser(source, results, is_gt=False).box_set()
    return LoadedBoxes(boxes, meta)


def parse_ground_truth(doc: Any, *, source: str = "ground truth") -> LoadedBoxes:
    """Validate a parsed ground-truth document, including its ego positions."""
    results, meta = _results_and_meta(doc, source)
    egos = _ego_positions(doc, results, source)
    parser = _Parser(source, results, is_gt=True)
    boxes = parser.box_set()
    parser.check_box_ego(egos)
    return LoadedBoxes(boxes, meta, egos)


def _results_and_meta(doc: Any, source: str) -> tuple[dict[str, Any], dict[str, Any]]:
    if not isinstance(doc, dict):
        raise EvaluationInputError(source, f"top level must be a JSON object, got {type(doc).__name__}")
    if "results" not in doc:
        raise EvaluationInputError(source, "no field 'results' (expected {\"results\": {sample_token: [boxes]}})")
    results = doc["results"]
    if not isinstance(results, dict):
        raise EvaluationInputError(source, "must map sample tokens to lists of boxes", field="results")
    for token, boxes in results.items():
        if not isinstance(boxes, list):
            raise EvaluationInputError(
                source, f"must be a list of boxes, got {type(boxes).__name__}", sample_token=token
            )
    meta = doc.get("meta", {})
    if not isinstance(meta, dict):
        raise EvaluationInputError(source, "must be a JSON object", field="meta")
    return results, meta


def _ego_positions(doc: dict[str, Any], results: dict[str, Any], source: str) -> dict[str, NDArray[np.float64]]:
    egos = doc.get("ego_translation")
    if not isinstance(egos, dict):
        raise EvaluationInputError(
            source, "ground truth needs a top-level object {sample_token: [x, y, z]} (ego position, global frame)",
            field="ego_translation",
        )
    out = {}
    for token in results:
        if token not in egos:
            raise EvaluationInputError(
                source, "no ego position for this sample", sample_token=token, field="ego_translation"
            )
        problem = _vector_problem(egos[token], 3, allow_null=False)
        if problem:
            raise EvaluationInputError(source, problem, sample_token=token, field="ego_translation")
        out[token] = np.asarray(egos[token], dtype=np.float64)
    return out


def _vector_problem(value: Any, length: int, *, allow_null: bool) -> str | None:
    """Why `value` is not a list of `length` finite numbers (None where allowed), or None."""
    if not isinstance(value, list):
        return f"expected a list of {length} numbers, got {_describe(value)}"
    if len(value) != length:
        return f"expected {length} numbers, got {len(value)}"
    for v in value:
        if v is None and allow_null:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return f"expected numbers, got {_describe(v)}"
        if math.isinf(v) or (math.isnan(v) and not allow_null):
            return f"values must be finite{' (or NaN/null)' if allow_null else ''}, got {v}"
    return None


def _number_matrix(values: list[Any], length: int, *, allow_null: bool) -> NDArray[np.float64] | None:
    """`values` as an (N, length) float array if every entry is a list of `length` numbers
    (None -> NaN where `allow_null`), else None. Type checks run in numpy, not per box."""
    if not values:
        return np.zeros((0, length))
    try:
        arr = np.array(values)
    except ValueError:  # ragged
        return None
    if arr.dtype.kind in "iuf" and arr.shape == (len(values), length):
        return arr.astype(np.float64).reshape(len(values), length)
    if arr.dtype != object or arr.shape != (len(values), length):
        return None  # strings, booleans, nesting or wrong lengths
    types = np.frompyfunc(type, 1, 1)(arr)
    null = types == type(None)
    if not ((types == float) | (types == int) | (null & allow_null)).all():
        return None
    arr[null] = np.nan
    return arr.astype(np.float64)


def _describe(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, (str, list, dict)) else repr(value)
    return f"{type(value).__name__} {text[:40]}"


class _Parser:
    """Gathers and validates the boxes of one document (the flat box order is file order)."""

    def __init__(self, source: str, results: dict[str, list[Any]], *, is_gt: bool) -> None:
        self.source = source
        self.is_gt = is_gt
        self.tokens = list(results)
        self.counts = np.array([len(v) for v in results.values()], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)])
        self.boxes = [box for v in results.values() for box in v]
        for k, box in enumerate(self.boxes):
            if not isinstance(box, dict):
                raise self.error(k, None, f"each box must be a JSON object, got {_describe(box)}")

    def error(self, k: int, field_name: str | None, problem: str) -> EvaluationInputError:
        sample = int(np.searchsorted(self.offsets, k, side="right") - 1)
        return EvaluationInputError(
            self.source, problem, sample_token=self.tokens[sample], box_index=int(k - self.offsets[sample]),
            field=field_name,
        )

    def values(self, key: str, default: Any = ...) -> list[Any]:
        if default is not ...:
            return [b.get(key, default) for b in self.boxes]
        try:
            return [b[key] for b in self.boxes]
        except KeyError:
            k = next(i for i, b in enumerate(self.boxes) if key not in b)
            raise self.error(k, key, "required field is missing") from None

    def vectors(
        self, key: str, length: int, *, allow_nan: bool = False, rows: list[int] | None = None
    ) -> NDArray[np.float64]:
        """(N, length) float array of a list-valued field (of the boxes `rows`, default all)."""
        if rows is None:
            values = self.values(key)
            rows = list(range(len(values)))
        else:
            values = [self.boxes[k][key] for k in rows]
        arr = _number_matrix(values, length, allow_null=allow_nan)
        if arr is None:
            for k, v in zip(rows, values):
                problem = _vector_problem(v, length, allow_null=allow_nan)
                if problem:
                    raise self.error(k, key, problem)
            raise self.error(rows[0], key, "malformed values")  # not reached: the scan finds the box
        bad = np.isinf(arr).any(axis=1) if allow_nan else ~np.isfinite(arr).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise self.error(rows[i], key, f"values must be finite, got {values[i]}")
        return arr

    def scalars(self, key: str, *, integer: bool, default: Any = ...) -> NDArray:
        values = self.values(key, default)
        arr = np.array(values) if values else np.zeros(0)
        if arr.dtype.kind in "iu" or (arr.dtype.kind == "f" and not integer):
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                k = int(np.argmax(~np.isfinite(arr)))
                raise self.error(k, key, f"must be a finite number, got {values[k]}")
            return arr.astype(np.int64 if integer else np.float64)
        for k, v in enumerate(values):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or (integer and float(v) != int(v)):
                wanted = "an integer" if integer else "a finite number"
                raise self.error(k, key, f"must be {wanted}, got {_describe(v)}")
        return np.array(values, dtype=np.int64 if integer else np.float64)

    def names(self, key: str, allowed: tuple[str, ...]) -> NDArray[np.str_]:
        values = self.values(key)
        allowed_set = set(allowed)
        try:
            clean = set(values) <= allowed_set and all(type(v) is str for v in set(values))
        except TypeError:  # an unhashable value (list, object)
            clean = False
        if not clean:
            k = next(k for k, v in enumerate(values) if not isinstance(v, str) or v not in allowed_set)
            kind = "class" if key == "detection_name" else "attribute"
            shown = ", ".join(repr(a) for a in allowed)
            raise self.error(k, key, f"unknown {kind} {_describe(values[k])}; expected one of {shown}")
        return np.array(values, dtype=np.str_).reshape(len(values))

    def box_set(self) -> BoxSet:
        """Validate every field and build the `BoxSet`."""
        size = self.vectors("size", 3)
        if len(size) and (size <= 0).any():
            k = int(np.argmax((size <= 0).any(axis=1)))
            raise self.error(k, "size", f"sizes [w, l, h] must be > 0, got {size[k].tolist()}")
        rotation = self.vectors("rotation", 4)
        if len(rotation) and (np.abs(rotation).sum(axis=1) == 0).any():
            k = int(np.argmax(np.abs(rotation).sum(axis=1) == 0))
            raise self.error(k, "rotation", "quaternion [w, x, y, z] must not be all zeros")
        self._check_sample_tokens()
        return BoxSet.create(
            self.tokens,
            np.repeat(np.arange(len(self.tokens)), self.counts),
            self.vectors("translation", 3),
            size,
            yaw_from_quaternions(rotation),
            # predictions may hold class-agnostic boxes, which only --protocol class-agnostic scores
            self.names("detection_name", CLASSES if self.is_gt else CLASSES + (AGNOSTIC_CLASS,)),
            velocity=self.vectors("velocity", 2, allow_nan=self.is_gt),
            detection_score=self.scalars("detection_score", integer=False, default=-1.0 if self.is_gt else ...),
            attribute_name=self.names("attribute_name", ATTRIBUTE_NAMES + ("",)),
            num_pts=self.scalars("num_pts", integer=True, default=... if self.is_gt else -1),
        )

    def _check_sample_tokens(self) -> None:
        given = self.values("sample_token", None)
        expected = np.repeat(np.array(self.tokens, dtype=object), self.counts)
        bad = [k for k, (g, e) in enumerate(zip(given, expected.tolist())) if g is not None and g != e]
        if bad:
            raise self.error(bad[0], "sample_token", f"{given[bad[0]]!r} differs from the sample it is listed under")

    def check_box_ego(self, egos: Mapping[str, NDArray[np.float64]]) -> None:
        """Per-box `ego_translation`, where given, must be the sample's ego position."""
        rows = [k for k, b in enumerate(self.boxes) if "ego_translation" in b]
        if not rows:
            return
        values = self.vectors("ego_translation", 3, rows=rows)
        table = np.array([egos[t] for t in self.tokens], dtype=np.float64).reshape(-1, 3)
        owners = np.repeat(np.arange(len(self.tokens)), self.counts)[rows]
        off = np.abs(values - table[owners]).max(axis=1) > EGO_TOLERANCE_M
        if off.any():
            i = int(np.argmax(off))
            raise self.error(rows[i], "ego_translation", (
                f"{values[i].tolist()} differs from the sample's top-level ego_translation "
                f"{table[owners[i]].tolist()}; it must be the ego position in the global frame "
                "(not the devkit's box-minus-ego vector)"))
