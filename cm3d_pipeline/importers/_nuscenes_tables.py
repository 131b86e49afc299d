"""The nuScenes tables of a dataroot, read directly from their JSON files (no devkit needed).

Extracts often come without some tables: `attribute`, `visibility`, `log` and `map` are optional
here (a warning each; attributes become "", no map location means no lanes). An unlabelled drive
may also come without `sample_annotation` (one warning: no ground truth, as v1.0-test's empty
table), and then `instance` and `category` are optional too; the other six are always required.
The devkit's derived fields are rebuilt the way `NuScenes.__make_reverse_index__` builds them
(sample_data `channel` / `sensor_modality`, a sample's keyframe `data` per channel and its
`anns`, an annotation's `category_name`), and `box_velocity` is the devkit's formula, so the
import equals the devkit's where both have the data (tests/importers compare them).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from cm3d_pipeline.errors import DatasetError

logger = logging.getLogger(__name__)

REQUIRED_TABLES = ("sensor", "calibrated_sensor", "ego_pose", "scene", "sample", "sample_data")
ANNOTATION_TABLES = ("sample_annotation", "instance", "category")  # required where sample_annotation is there
OPTIONAL_TABLES = ("attribute", "visibility", "log", "map")
_WHAT_IS_LOST = {"attribute": "ground-truth attributes are ''", "visibility": "cm3d does not read it, nothing is lost",
                 "log": "no map location, so no lanes", "map": "cm3d does not read the map masks, nothing is lost"}

# nuscenes.eval.detection.utils.category_to_detection_name (devkit 1.2.0), as data
DETECTION_NAMES = {
    "movable_object.barrier": "barrier", "vehicle.bicycle": "bicycle", "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus", "vehicle.car": "car", "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle", "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian", "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian", "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer", "vehicle.truck": "truck",
}


def detection_name(category_name: str) -> str | None:
    """The detection class of a nuScenes category, or None for categories outside the 10 classes."""
    return DETECTION_NAMES.get(category_name)


def find_version(dataroot: Path) -> str:
    """The one table folder of a dataroot (a folder holding scene.json), for a missing --version.

    Raises:
        DatasetError: none or several folders hold a scene.json.
    """
    found = sorted(p.parent.name for p in Path(dataroot).glob("*/scene.json"))
    if len(found) != 1:
        what = "no folder holds scene.json" if not found else f"several table folders: {', '.join(found)}"
        raise DatasetError(dataroot, f"cannot tell the nuScenes table version ({what}); pass --version")
    return found[0]


class NuScenesTables:
    """The tables of `<dataroot>/<version>/`, indexed by token.

    Raises (on construction):
        DatasetError: the folder or a required table is missing, a table is not a JSON list of
            records with tokens, or a record points at a token its table does not have.
    """

    def __init__(self, dataroot: str | Path, version: str) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        self.table_root = self.dataroot / version
        if not self.table_root.is_dir():
            raise DatasetError(self.table_root, "no such nuScenes table folder (check DATAROOT and --version)")
        tables = {p.name.removesuffix(".json") for p in self.table_root.glob("*.json") if p.is_file()}
        annotated = "sample_annotation" in tables
        required = REQUIRED_TABLES + (ANNOTATION_TABLES if annotated else ())
        for table in required:
            if table not in tables:
                raise DatasetError(self.table_root / f"{table}.json", "required nuScenes table is missing")
        if not annotated:
            logger.warning("%s: no sample_annotation.json: an unlabelled drive, imported without ground truth "
                           "(its pseudo-labels can be made, not scored)", self.table_root)
        self.missing = [t for t in OPTIONAL_TABLES if t not in tables]
        for table in self.missing:
            logger.warning("%s: optional nuScenes table %s.json is missing: %s", self.table_root, table, _WHAT_IS_LOST[table])
        self._rows: dict[str, list[dict]] = {}
        self._index: dict[str, dict[str, dict]] = {}
        present = tuple(t for t in ANNOTATION_TABLES + OPTIONAL_TABLES if t not in required and t in tables)
        for table in required + present:
            self._load(table)
        self._derive()

    def rows(self, table: str) -> list[dict]:
        """Every record of a table (empty for a missing optional table)."""
        return self._rows.get(table, [])

    def has(self, table: str) -> bool:
        return table in self._rows

    def get(self, table: str, token: str, *, referenced_by: str = "") -> dict:
        """The record of `token` in `table`.

        Raises:
            DatasetError: the table has no such token (naming what referenced it).
        """
        try:
            return self._index[table][token]
        except KeyError:
            by = f" (referenced by {referenced_by})" if referenced_by else ""
            raise DatasetError(self.table_root / f"{table}.json", f"no record with token {token!r}{by}") from None

    def box_velocity(self, annotation_token: str, max_time_diff: float = 1.5) -> np.ndarray:
        """Velocity (vx, vy, vz) in m/s of an annotation from its neighbours along the instance,
        as `NuScenes.box_velocity`: central difference over prev/next (up to twice max_time_diff
        apart), else one-sided; NaN for a lone annotation or too long a gap."""
        current = self.get("sample_annotation", annotation_token)
        has_prev, has_next = current["prev"] != "", current["next"] != ""
        if not has_prev and not has_next:
            return np.full(3, np.nan)
        first = self.get("sample_annotation", current["prev"]) if has_prev else current
        last = self.get("sample_annotation", current["next"]) if has_next else current
        time_diff = 1e-6 * (self.get("sample", last["sample_token"])["timestamp"]
                            - self.get("sample", first["sample_token"])["timestamp"])
        if has_prev and has_next:
            max_time_diff *= 2
        if time_diff > max_time_diff:
            return np.full(3, np.nan)
        return (np.asarray(last["translation"], dtype=np.float64) - np.asarray(first["translation"], dtype=np.float64)) / time_diff

    def _load(self, table: str) -> None:
        path = self.table_root / f"{table}.json"
        try:
            rows = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise DatasetError(path, f"cannot read the table ({type(exc).__name__}: {exc})") from exc
        if not isinstance(rows, list) or not all(isinstance(r, dict) and "token" in r for r in rows):
            raise DatasetError(path, "not a JSON list of records with a 'token' field")
        self._rows[table] = rows
        self._index[table] = {r["token"]: r for r in rows}

    def _derive(self) -> None:
        """The fields the devkit adds when it loads the tables (see module docstring)."""
        try:
            for sd in self.rows("sample_data"):
                where = f"sample_data {sd['token']}"
                cs = self.get("calibrated_sensor", sd["calibrated_sensor_token"], referenced_by=where)
                sensor = self.get("sensor", cs["sensor_token"], referenced_by=f"calibrated_sensor {cs['token']}")
                sd["channel"], sd["sensor_modality"] = sensor["channel"], sensor["modality"]
            for sample in self.rows("sample"):
                sample["data"], sample["anns"] = {}, []
            for sd in self.rows("sample_data"):
                if sd["is_key_frame"]:
                    self.get("sample", sd["sample_token"], referenced_by=f"sample_data {sd['token']}")["data"][sd["channel"]] = sd["token"]
            for ann in self.rows("sample_annotation"):
                where = f"sample_annotation {ann['token']}"
                instance = self.get("instance", ann["instance_token"], referenced_by=where)
                ann["category_name"] = self.get("category", instance["category_token"],
                                                referenced_by=f"instance {instance['token']}")["name"]
                self.get("sample", ann["sample_token"], referenced_by=where)["anns"].append(ann["token"])
        except (KeyError, TypeError) as exc:
            raise DatasetError(self.table_root, f"malformed nuScenes tables (field {exc} missing or of the wrong type)") from exc

    def attribute_name(self, annotation: dict) -> str:
        """The first attribute of an annotation, "" when it has none or the attribute table is missing."""
        tokens = annotation.get("attribute_tokens") or []
        if not tokens or not self.has("attribute"):
            return ""
        return self.get("attribute", tokens[0], referenced_by=f"sample_annotation {annotation['token']}")["name"]

    def location(self, scene: dict) -> str | None:
        """The map location of a scene's log, None when the log table is missing."""
        if not self.has("log"):
            return None
        return self.get("log", scene["log_token"], referenced_by=f"scene {scene['name']}")["location"]
