"""The code location's model and labeling settings for a data root: `$CM3D_HOME/resources.json`.

Optional; `cm3d demo` writes one for its folder, so that `CM3D_HOME=<demo> dagster dev` (and its
relabel schedule, which compares stored labels with these settings) uses the models the demo
labelled with. Format: {"detector": {Detector2D fields}, "segmenter": {Segmenter fields},
"labeling": {dotted LabelingConfig overrides}, "paths": {"logs": ..., "labels": ...}}, every key
optional. `paths` is what `cm3d label --logs L --labels Y` recorded: the roots the instance's
materializations were made with, which the code location then reads ($CM3D_LOGS / $CM3D_LABELS,
when set, still win).
"""

import json
import os
from pathlib import Path
from typing import Any

import pydantic

from cm3d_pipeline import paths
from cm3d_pipeline.atomic import atomic_write_json
from cm3d_pipeline.errors import Cm3dError
from resources.labeling import LabelingSettings
from resources.models import Detector2D, Segmenter

FILE_NAME = "resources.json"
_KINDS = {"detector": Detector2D, "segmenter": Segmenter}
_PATHS = {"logs": (paths.LOGS_ENV, "log_dir"), "labels": (paths.LABELS_ENV, "label_root")}  # key -> (env var, build_resources argument)


def settings_path(root: str | Path | None = None) -> Path:
    return paths.data_root(root) / FILE_NAME


def load_resource_settings(root: str | Path | None = None) -> dict[str, Any]:
    """The resources the file defines ({} when there is none).

    Raises:
        Cm3dError: the file is not JSON, or names an unknown section or field (naming the file and field).
    """
    path = settings_path(root)
    doc = _read(path)
    out: dict[str, Any] = {}
    for key, (env, argument) in _PATHS.items():
        if doc.get("paths", {}).get(key) and not os.environ.get(env, "").strip():
            out[argument] = doc["paths"][key]
    for kind, cls in _KINDS.items():
        if kind in doc:
            extra = sorted(set(doc[kind]) - set(cls.model_fields))
            if extra:
                raise Cm3dError(f"{path}: {kind}.{extra[0]} is not a {cls.__name__} field")
            try:
                out[kind] = cls(**doc[kind])
            except pydantic.ValidationError as exc:
                raise Cm3dError(f"{path}: {kind}: {str(exc).splitlines()[-2].strip()} {str(exc).splitlines()[-1].strip()}") from exc
    if "labeling" in doc:
        out["labeling"] = LabelingSettings.from_overrides(doc["labeling"])
        out["labeling"].build()  # a bad field fails here, naming it
    return out


def _read(path: Path) -> dict[str, Any]:
    """The file's sections, validated at the top level ({} when there is no file)."""
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
    except ValueError as exc:
        raise Cm3dError(f"{path}: not JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise Cm3dError(f"{path}: expected a JSON object with sections detector, segmenter, labeling, paths")
    unknown = sorted(set(doc) - {*_KINDS, "labeling", "paths"})
    if unknown:
        raise Cm3dError(f"{path}: unknown section {unknown[0]!r}; sections: detector, segmenter, labeling, paths")
    bad = sorted(set(doc.get("paths", {})) - set(_PATHS)) if isinstance(doc.get("paths", {}), dict) else ["(not an object)"]
    if bad:
        raise Cm3dError(f"{path}: paths.{bad[0]} is not a path of the file; paths: logs, labels")
    return doc


def recorded_paths(root: str | Path | None = None) -> dict[str, str]:
    """The roots `cm3d label` recorded for the data root's code location: {"logs": ..., "labels": ...}, each optional."""
    return {k: str(v) for k, v in _read(settings_path(root)).get("paths", {}).items() if v}


def record_paths(*, logs: str, labels: str, root: str | Path | None = None) -> Path:
    """Record the log and label roots the code location is to read, keeping the file's other sections."""
    path = settings_path(root)
    doc = _read(path)
    doc["paths"] = {"logs": str(logs), "labels": str(labels)}
    return atomic_write_json(path, doc)


def save_resource_settings(root: str | Path, *, detector: Detector2D, segmenter: Segmenter,
                           labeling: dict[str, Any] | None = None) -> Path:
    """Write the file for a data root (what `cm3d demo` does for its folder)."""
    doc = {"detector": detector.model_dump(exclude_defaults=True), "segmenter": segmenter.model_dump(exclude_defaults=True),
           "labeling": labeling or {}}
    recorded = _read(settings_path(root)).get("paths")
    if recorded:
        doc["paths"] = recorded
    return atomic_write_json(settings_path(root), doc)
