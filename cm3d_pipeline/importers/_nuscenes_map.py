"""Lanes and lane connectors from the nuScenes map expansion (maps/expansion/<location>.json).

The expansion JSON is parsed directly (NuScenesMap would also build every polygon layer) and
each lane's arcline paths are discretised at 0.5 m with the devkit's
`arcline_path_utils.discretize_lane`, the same poses NuScenesMap.discretize_lanes returns. The
map is 2-D, so lane z is 0 (nuScenes ego poses have z = 0 too). Lanes are cropped to the
scene's ego trajectory plus a margin.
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
_LAYERS = (("lane", "lane"), ("lane_connector", "lane_connector"))


class ExpansionMaps:
    """The map expansion of a dataroot, loaded once per location.

    Args:
        dataroot: the nuScenes dataroot (holding maps/expansion/).
    """

    def __init__(self, dataroot: Path) -> None:
        self.folder = Path(dataroot) / "maps" / "expansion"
        self._cache: dict[str, list[tuple[Lane, NDArray, NDArray]] | None] = {}

    def lanes_near(self, location: str, xy_min: NDArray, xy_max: NDArray, margin_m: float) -> list[Lane]:
        """Lanes with a point inside the box [xy_min - margin, xy_max + margin] (global frame).

        Returns an empty list when the location has no expansion file.
        """
        lanes = self._load(location)
        if lanes is None:
            return []
        lo = np.asarray(xy_min, dtype=np.float64) - margin_m
        hi = np.asarray(xy_max, dtype=np.float64) + margin_m
        return [lane for lane, l_min, l_max in lanes if np.all(l_max >= lo) and np.all(l_min <= hi)
                and _any_inside(lane.points_xyz[:, :2], lo, hi)]

    def _load(self, location: str) -> list[tuple[Lane, NDArray, NDArray]] | None:
        if location in self._cache:
            return self._cache[location]
        path = self.folder / f"{location}.json"
        if not path.is_file():
            logger.info("no map expansion at %s; the log gets no lanes", path)
            self._cache[location] = None
            return None
        try:
            import nuscenes.map_expansion.arcline_path_utils  # noqa: F401  (the reference arcline discretisation)
        except ImportError:
            logger.warning("%s: lanes need nuscenes-devkit (pip install 'cm3d[nuscenes]'); the log gets no lanes", path)
            self._cache[location] = None
            return None
        lanes = [(lane, lane.points_xyz[:, :2].min(0), lane.points_xyz[:, :2].max(0)) for lane in read_lanes(path)]
        self._cache[location] = lanes
        return lanes


def read_lanes(path: Path) -> list[Lane]:
    """All lanes and lane connectors of an expansion file, discretised along travel.

    Raises:
        DatasetError: the file is not valid JSON, predates map version 1.3 (no arcline paths),
            or an arcline path is malformed.
    """
    from nuscenes.map_expansion.arcline_path_utils import discretize_lane

    try:
        expansion = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DatasetError(path, f"cannot read the map expansion ({exc})") from exc
    if str(expansion.get("version", "1.0")) < "1.3" or "arcline_path_3" not in expansion:
        raise DatasetError(path, "map expansion older than version 1.3 (no arcline_path_3); download the v1.3 maps")
    arclines = expansion["arcline_path_3"]
    lanes = []
    for layer, kind in _LAYERS:
        for record in expansion.get(layer, []):
            token = record["token"]
            try:
                poses = np.asarray(discretize_lane(arclines.get(token, []), RESOLUTION_M), dtype=np.float64)
            except (KeyError, TypeError, ValueError, ZeroDivisionError) as exc:
                raise DatasetError(path, f"{layer} {token}: malformed arcline path ({exc})") from exc
            points = _dedupe(poses.reshape(-1, 3)[:, :2])
            if len(points) >= 2:
                lanes.append(Lane(lane_id=token, kind=kind, points_xyz=np.c_[points, np.zeros(len(points))]))
    logger.info("%s: %d lanes and lane connectors", path.name, len(lanes))
    return lanes


def _dedupe(xy: NDArray, min_step_m: float = 1e-3) -> NDArray:
    """Drop consecutive repeats (discretize_lane repeats the joint of consecutive arcline paths)."""
    if len(xy) < 2:
        return xy
    keep = np.r_[True, np.linalg.norm(np.diff(xy, axis=0), axis=1) > min_step_m]
    return xy[keep]


def _any_inside(xy: NDArray, lo: NDArray, hi: NDArray) -> bool:
    return bool(np.any(np.all((xy >= lo) & (xy <= hi), axis=1)))
