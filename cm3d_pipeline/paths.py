"""Where cm3d keeps its data: one configurable root, resolved when used (never at import).

The log, label and export folders may also be fsspec URLs (s3://bucket/prefix, see
cm3d_pipeline.storage), set per command or for the code location by $CM3D_LOGS, $CM3D_LABELS
and $CM3D_EXPORTS.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from cm3d_pipeline.storage import StoragePath, as_path

HOME_ENV = "CM3D_HOME"
# Where a deployment keeps logs, labels and exports when not under $CM3D_HOME (e.g. s3:// URLs).
LOGS_ENV, LABELS_ENV, EXPORTS_ENV = "CM3D_LOGS", "CM3D_LABELS", "CM3D_EXPORTS"

# Scene names (log file stems), partition keys and asset names become folder and file names in
# the label store: they are checked against this rule before any path is built from them.
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
MAX_NAME = 128
SCENE_NAME_RULE = f"a scene name is 1-{MAX_NAME} letters, digits, '_', '-' or '.', starting with a letter or digit"


def valid_scene_name(name: str) -> bool:
    """Whether `name` may be a scene (or partition key part): file stem, partition key and folder at once."""
    return isinstance(name, str) and len(name) <= MAX_NAME and bool(_NAME.match(name))


def data_root(explicit: str | Path | None = None) -> Path:
    """The data root: `explicit` if given, else $CM3D_HOME, else ~/.cm3d."""
    if explicit:
        return Path(explicit).expanduser()
    env = os.environ.get(HOME_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cm3d"


def _located(explicit: str | Path | None, env: str, default: str) -> StoragePath:
    """`explicit`, else $`env`, else <data root>/`default`: a local path or a URL (cm3d_pipeline.storage)."""
    chosen = explicit or os.environ.get(env, "").strip()
    return as_path(chosen) if chosen else data_root() / default


def log_dir(explicit: str | Path | None = None) -> StoragePath:
    """Directory of the MCAP sensor logs: `explicit`, else $CM3D_LOGS, else <data root>/logs."""
    return _located(explicit, LOGS_ENV, "logs")


def label_dir(explicit: str | Path | None = None) -> StoragePath:
    """Root of the label store: `explicit`, else $CM3D_LABELS, else <data root>/labels."""
    return _located(explicit, LABELS_ENV, "labels")


def export_dir(explicit: str | Path | None = None) -> StoragePath:
    """Folder of the scene exports: `explicit`, else $CM3D_EXPORTS, else <data root>/exports."""
    return _located(explicit, EXPORTS_ENV, "exports")
