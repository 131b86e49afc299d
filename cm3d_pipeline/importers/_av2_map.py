"""Lane centrelines from an Argoverse 2 vector map (map/log_map_archive_*.json, city frame).

Each lane segment has left and right boundaries, both ordered along the travel direction. The
centreline is the mean of the two boundaries after resampling each to the same number of points
equally spaced by arc length (as av2's `compute_midpoint_line`), about one point per 0.5 m.
Segments inside an intersection (`is_intersection`) become kind "lane_connector". Bike lanes
are left out: nuScenes map lanes, whose direction the labeler uses for vehicle headings, are
vehicle lanes.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from cm3d_pipeline.errors import DatasetError
from cm3d_pipeline.sensors.records import Lane

logger = logging.getLogger(__name__)

RESOLUTION_M = 0.5
_SKIPPED_LANE_TYPES = ("BIKE",)


def find_map_file(log_dir: Path) -> Path | None:
    """The log's vector map archive, or None when the log has none."""
    found = sorted((log_dir / "map").glob("log_map_archive_*.json"))
    return found[0] if found else None


def read_lanes(path: Path) -> list[Lane]:
    """Lane and lane-connector centrelines (global = city frame), ordered along travel.

    Raises:
        DatasetError: the file is not valid JSON or a lane segment lacks its boundaries.
    """
    try:
        archive = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DatasetError(path, f"cannot read the vector map ({exc})") from exc
    segments = archive.get("lane_segments")
    if not isinstance(segments, dict):
        raise DatasetError(path, "the vector map has no 'lane_segments'")
    lanes = []
    for key, seg in segments.items():
        if seg.get("lane_type") in _SKIPPED_LANE_TYPES:
            continue
        try:
            left = _polyline(seg["left_lane_boundary"])
            right = _polyline(seg["right_lane_boundary"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(path, f"lane segment {key}: malformed boundaries ({exc})") from exc
        kind = "lane_connector" if seg.get("is_intersection") else "lane"
        lanes.append(Lane(lane_id=str(seg.get("id", key)), kind=kind, points_xyz=centreline(left, right)))
    logger.debug("%s: %d lanes", path.name, len(lanes))
    return lanes


def centreline(left: NDArray, right: NDArray, resolution_m: float = RESOLUTION_M) -> NDArray:
    """Mean of two boundaries (M, 3) resampled to a common count; (K >= 2, 3)."""
    length = max(_length(left), _length(right))
    n = max(2, int(np.ceil(length / resolution_m)) + 1)
    return 0.5 * (resample(left, n) + resample(right, n))


def resample(polyline: NDArray, n: int) -> NDArray:
    """`n` points equally spaced by arc length along a polyline (M >= 2, 3), ends kept."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(polyline[:1], n, axis=0)
    targets = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(targets, s, polyline[:, k]) for k in range(3)], axis=1)


def _polyline(points: list[dict]) -> NDArray:
    pts = np.array([[p["x"], p["y"], p.get("z", 0.0)] for p in points], dtype=np.float64)
    if pts.ndim != 2 or len(pts) < 2:
        raise ValueError("a boundary needs at least 2 points")
    return pts


def _length(polyline: NDArray) -> float:
    return float(np.linalg.norm(np.diff(polyline, axis=0), axis=1).sum())
