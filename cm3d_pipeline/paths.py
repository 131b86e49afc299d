"""Where cm3d keeps its data: one configurable root, resolved when used (never at import).

The log and label folders may also be fsspec URLs (s3://bucket/prefix): see cm3d_pipeline.storage.
"""

from __future__ import annotations

import os
from pathlib import Path

from cm3d_pipeline.storage import StoragePath, as_path

HOME_ENV = "CM3D_HOME"


def data_root(explicit: str | Path | None = None) -> Path:
    """The data root: `explicit` if given, else $CM3D_HOME, else ~/.cm3d."""
    if explicit:
        return Path(explicit).expanduser()
    env = os.environ.get(HOME_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cm3d"


def log_dir(explicit: str | Path | None = None) -> StoragePath:
    """Directory of the MCAP sensor logs: `explicit` (a path or URL), else <data root>/logs."""
    return as_path(explicit) if explicit else data_root() / "logs"


def label_dir(explicit: str | Path | None = None) -> StoragePath:
    """Root of the label store: `explicit` (a path or URL), else <data root>/labels."""
    return as_path(explicit) if explicit else data_root() / "labels"
