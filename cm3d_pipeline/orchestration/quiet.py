"""Quiet by default: no Dagster beta/preview warnings, alembic migration or AWS credential lines, no telemetry.

`cm3d -v` and CM3D_VERBOSE=1 (for the code location) show them again.
"""

from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path

# Dagster's BetaWarning / PreviewWarning / SupersessionWarning, matched by message so that
# quieting does not import Dagster.
_DAGSTER_WARNINGS = (r".*is currently in (beta|preview)", r".*has been superseded", r".*is deprecated and will be removed")
_NOISY_LOGGERS = ("alembic", "alembic.runtime.migration", "botocore", "aiobotocore", "s3fs", "fsspec")
INSTANCE_YAML = "telemetry:\n  enabled: false\n"


def verbose_requested() -> bool:
    return os.environ.get("CM3D_VERBOSE", "") not in ("", "0")


def quiet_dagster() -> None:
    """Hide Dagster's stability warnings and the SQLite migration log lines (unless CM3D_VERBOSE)."""
    if verbose_requested():
        return
    for pattern in _DAGSTER_WARNINGS:
        warnings.filterwarnings("ignore", message=pattern)
    for name in _NOISY_LOGGERS:
        logging.getLogger(name).setLevel(logging.WARNING)


def prepare_instance_home(home: str | Path) -> Path:
    """Create a Dagster home for cm3d's own runs, with telemetry off when it has no dagster.yaml yet."""
    home = Path(home)
    home.mkdir(parents=True, exist_ok=True)
    config = home / "dagster.yaml"
    if not config.exists() or not config.read_text().strip():
        config.write_text(INSTANCE_YAML)
    return home


def instance_home() -> tuple[Path, bool]:
    """$DAGSTER_HOME, set to <data root>/dagster when unset, prepared; and whether it was unset."""
    from cm3d_pipeline import paths

    unset = not os.environ.get("DAGSTER_HOME")
    if unset:
        os.environ["DAGSTER_HOME"] = str(paths.data_root() / "dagster")
    return prepare_instance_home(os.environ["DAGSTER_HOME"]), unset
