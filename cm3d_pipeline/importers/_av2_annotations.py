"""Argoverse 2 cuboids (annotations.feather, ego frame per LiDAR sweep) -> global BOX_SCHEMA rows.

- Classes: data/av2_categories.json; categories mapped to null (or missing from the table, with
  a warning) are dropped and counted.
- Frame: AV2 cuboids are upright in the ego frame at their sweep; the global yaw is the heading
  of the box x axis in the city frame. The ego's tilt (a few degrees on Pittsburgh's hills) is
  lost, because BOX_SCHEMA boxes are upright in the global frame: points-in-box counts match
  `num_interior_pts` only when the box is moved back into the ego/LiDAR frame (docs/importers.md).
- Velocity: AV2 has none; it is the centred difference of the track's city-frame centres about
  0.5 s before and after (nuScenes' 2 Hz spacing), one-sided at track ends, NaN for a track
  seen once (as nusc.box_velocity).
- Attributes: by speed (data/importer_attributes.json); a bicycle or motorcycle whose
  BICYCLIST / MOTORCYCLIST box centre lies on its footprint gets cycle.with_rider.
"""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
from numpy.typing import NDArray

from cm3d_pipeline.boxes import boxes_table
from cm3d_pipeline.errors import DatasetError
from cm3d_pipeline.importers._common import attributes_from_motion, heading_in_parent, load_data_json, quats_to_matrices
from cm3d_pipeline.importers._poses import PoseTable

logger = logging.getLogger(__name__)

_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m",
            "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m", "num_interior_pts")
_VELOCITY_HALF_WINDOW_NS = 500_000_000
_VELOCITY_MAX_SPAN_NS = 3_000_000_000  # as nusc.box_velocity: 2 x 1.5 s for a centred difference
_RIDER_MARGIN_M = 0.3


def read_feather(path: Path, columns: tuple[str, ...]) -> pa.Table:
    """An Argoverse 2 feather table that must have `columns`.

    Raises:
        DatasetError: the file is missing, cannot be read, or lacks a column.
    """
    if not path.is_file():
        raise DatasetError(path, "required Argoverse 2 file is missing")
    try:
        table = feather.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DatasetError(path, f"cannot read the feather file ({exc})") from exc
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise DatasetError(path, f"missing columns {missing}")
    return table


def read_annotations(path: Path) -> dict[str, NDArray]:
    """Columns of an AV2 annotations.feather as numpy arrays (DatasetError when unreadable)."""
    table = read_feather(path, tuple(_COLUMNS))
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in _COLUMNS}


def keyframe_boxes(ann: dict[str, NDArray], poses: PoseTable, keyframe_times_ns: list[int], scene: str,
                   source: Path) -> tuple[dict[int, pa.Table], Counter]:
    """BOX_SCHEMA tables (global frame) for each keyframe time, and the dropped-category counts.

    Args:
        ann: columns from `read_annotations` (all annotated times; used for velocities).
        poses: city_SE3_egovehicle.
        keyframe_times_ns: LiDAR times of the keyframes, in keyframe order.
        scene: scene name for the `scene` column.
        source: the annotations file (named in errors).
    """
    table = load_data_json("av2_categories.json")
    mapping: dict[str, str | None] = dict(table["categories"])
    unknown = sorted(set(ann["category"]) - set(mapping))
    if unknown:
        logger.warning("%s: categories %s are not in data/av2_categories.json; their boxes are dropped", source, unknown)
        mapping.update({c: None for c in unknown})
    times = ann["timestamp_ns"].astype(np.int64)
    centre_global, yaw_global = _to_global(ann, poses, times)
    velocity = _velocities(ann["track_uuid"], times, centre_global)
    out: dict[int, pa.Table] = {}
    dropped: Counter = Counter()
    for frame, t in enumerate(keyframe_times_ns):
        rows = np.flatnonzero(times == t)
        classes = [mapping[c] for c in ann["category"][rows]]
        dropped.update(c for c, cls in zip(ann["category"][rows], classes) if cls is None)
        keep = rows[[cls is not None for cls in classes]]
        kept_classes = [mapping[c] for c in ann["category"][keep]]
        attributes = _attributes(ann, rows, keep, kept_classes, velocity[keep], table["rider_of"])
        out[t] = boxes_table({
            "scene": scene, "frame": frame, "timestamp": int(t), "class": kept_classes, "score": 1.0,
            "x": centre_global[keep, 0], "y": centre_global[keep, 1], "z": centre_global[keep, 2],
            "length": ann["length_m"][keep].astype(np.float64), "width": ann["width_m"][keep].astype(np.float64),
            "height": ann["height_m"][keep].astype(np.float64), "yaw": yaw_global[keep],
            "vx": velocity[keep, 0], "vy": velocity[keep, 1], "source": "ground_truth",
            "heading_source": "ground_truth", "track_id": [str(u) for u in ann["track_uuid"][keep]],
            "num_points": ann["num_interior_pts"][keep].astype(np.int64), "attribute": attributes,
        })
    return out, dropped


def _to_global(ann: dict[str, NDArray], poses: PoseTable, times: NDArray) -> tuple[NDArray, NDArray]:
    """City-frame centres (N, 3) and headings (N,) of all cuboids."""
    unique, inverse = np.unique(times, return_inverse=True)
    T = poses.at(unique)[inverse]  # (N, 4, 4) city_SE3_egovehicle at each cuboid's sweep
    centre_ego = np.stack([ann["tx_m"], ann["ty_m"], ann["tz_m"]], 1).astype(np.float64)
    centre = np.einsum("nij,nj->ni", T[:, :3, :3], centre_ego) + T[:, :3, 3]
    R_box = quats_to_matrices(np.stack([ann["qw"], ann["qx"], ann["qy"], ann["qz"]], 1))
    yaw_ego = np.arctan2(R_box[:, 1, 0], R_box[:, 0, 0])
    return centre, heading_in_parent(T[:, :3, :3], yaw_ego)


def _velocities(tracks: NDArray, times: NDArray, centre: NDArray) -> NDArray:
    """(N, 2) city-frame velocity (m/s) per cuboid from its track (see module docstring)."""
    velocity = np.full((len(times), 2), np.nan)
    order = np.lexsort((times, tracks))
    bounds = np.flatnonzero(np.r_[True, tracks[order][1:] != tracks[order][:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:]):
        idx = order[a:b]
        t = times[idx]
        if len(idx) < 2:
            continue
        before = np.clip(np.searchsorted(t, t - _VELOCITY_HALF_WINDOW_NS), 0, len(t) - 1)
        after = np.clip(np.searchsorted(t, t + _VELOCITY_HALF_WINDOW_NS, side="right") - 1, 0, len(t) - 1)
        after = np.maximum(after, np.arange(len(t)))
        before = np.minimum(before, np.arange(len(t)))
        span = (t[after] - t[before]).astype(np.float64)
        ok = (span > 0) & (span <= _VELOCITY_MAX_SPAN_NS)
        dxy = centre[idx[after], :2] - centre[idx[before], :2]
        velocity[idx[ok]] = dxy[ok] / (span[ok, None] * 1e-9)
    return velocity


def _attributes(ann: dict[str, NDArray], rows: NDArray, keep: NDArray, classes: list[str], velocity: NDArray,
                rider_of: dict[str, str]) -> list[str]:
    """Speed-based attributes; cycles with a rider box on them get cycle.with_rider."""
    attributes = attributes_from_motion(classes, np.linalg.norm(velocity, axis=1))
    riders = [r for r in rows if ann["category"][r] in rider_of]
    for k, (row, cls) in enumerate(zip(keep, classes)):
        if cls not in ("bicycle", "motorcycle"):
            continue
        for r in riders:
            if rider_of[ann["category"][r]] == cls and _centre_on_footprint(ann, r, row):
                attributes[k] = "cycle.with_rider"
                break
    return attributes


def _centre_on_footprint(ann: dict[str, NDArray], rider: int, cycle: int) -> bool:
    """Whether the rider's centre lies on the cycle's footprint (ego frame, with a margin)."""
    R = quats_to_matrices(np.array([[ann[k][cycle] for k in ("qw", "qx", "qy", "qz")]]))[0]
    d = np.array([ann["tx_m"][rider] - ann["tx_m"][cycle], ann["ty_m"][rider] - ann["ty_m"][cycle], 0.0])
    local = R.T @ d
    return bool(abs(local[0]) <= ann["length_m"][cycle] / 2 + _RIDER_MARGIN_M
                and abs(local[1]) <= ann["width_m"][cycle] / 2 + _RIDER_MARGIN_M)
