"""The code location's model and labeling settings for a data root: `$CM3D_HOME/resources.json`.

Optional; `cm3d demo` writes one for its folder, so that `CM3D_HOME=<demo> dagster dev` (and its
relabel schedule, which compares stored labels with these settings) uses the models the demo
labelled with. Format: {"detector": {Detector2D fields}, "segmenter": {Segmenter fields},
"labeling": {dotted LabelingConfig overrides}}, every key optional.
"""

import json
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


def settings_path(root: str | Path | None = None) -> Path:
    return paths.data_root(root) / FILE_NAME


def load_resource_settings(root: str | Path | None = None) -> dict[str, Any]:
    """The resources the file defines ({} when there is none).

    Raises:
        Cm3dError: the file is not JSON, or names an unknown section or field (naming the file and field).
    """
    path = settings_path(root)
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
    except ValueError as exc:
        raise Cm3dError(f"{path}: not JSON ({exc})") from exc
    unknown = sorted(set(doc) - {*_KINDS, "labeling"})
    if unknown:
        raise Cm3dError(f"{path}: unknown section {unknown[0]!r}; sections: detector, segmenter, labeling")
    out: dict[str, Any] = {}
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


def save_resource_settings(root: str | Path, *, detector: Detector2D, segmenter: Segmenter,
                           labeling: dict[str, Any] | None = None) -> Path:
    """Write the file for a data root (what `cm3d demo` does for its folder)."""
    doc = {"detector": detector.model_dump(exclude_defaults=True), "segmenter": segmenter.model_dump(exclude_defaults=True),
           "labeling": labeling or {}}
    return atomic_write_json(settings_path(root), doc)
