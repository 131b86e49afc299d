"""Where cm3d keeps its data: one configurable root, resolved when used (never at import)."""

from __future__ import annotations

import os
from pathlib import Path

HOME_ENV = "CM3D_HOME"


def data_root(explicit: str | Path | None = None) -> Path:
    """The data root: `explicit` if given, else $CM3D_HOME, else ~/.cm3d."""
    if explicit:
        return Path(explicit).expanduser()
    env = os.environ.get(HOME_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cm3d"


def log_dir(explicit: str | Path | None = None) -> Path:
    """Directory of the MCAP sensor logs: `explicit`, else <data root>/logs."""
    return Path(explicit).expanduser() if explicit else data_root() / "logs"


def label_dir(explicit: str | Path | None = None) -> Path:
    """Root of the label store: `explicit`, else <data root>/labels."""
    return Path(explicit).expanduser() if explicit else data_root() / "labels"
