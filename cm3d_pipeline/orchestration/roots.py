"""One instance, one label root: the roots `cm3d label` writes to are the ones its code location reads.

`dagster dev` / `dagster asset materialize` build their resources from $CM3D_LABELS / $CM3D_LOGS,
else the roots recorded in `$CM3D_HOME/resources.json` (`paths`), else `$CM3D_HOME/labels|logs`.
`cm3d label --labels Y` records Y there when the instance holds no labels yet (or holds Y's), and
refuses, in one line naming both roots, to put a second root's materializations in an instance.
"""

from __future__ import annotations

import os

import dagster as dg

from cm3d_pipeline import paths
from cm3d_pipeline.errors import Cm3dError
from cm3d_pipeline.storage import StoragePath, as_path
from resources.settings_file import record_paths, recorded_paths

FIRST_ASSET = dg.AssetKey("scene_manifest")  # every labeled scene has one


def _labels_env() -> str:
    return os.environ.get(paths.LABELS_ENV, "").strip()


def location_label_root() -> StoragePath:
    """The label root the code location of this data root reads."""
    return as_path(_labels_env() or recorded_paths().get("labels") or paths.label_dir())


def choose_roots(instance: dg.DagsterInstance, logs: StoragePath, labels: str | None) -> StoragePath:
    """The label root for `cm3d label --labels LABELS` on `instance`, recorded for its code location.

    Raises:
        Cm3dError: LABELS differs from the root the code location reads, and $CM3D_LABELS fixes
            that root or the instance already holds labels made in it.
    """
    env, current = _labels_env(), location_label_root()
    chosen = as_path(labels) if labels else current
    if str(chosen) != str(current):
        if env:
            raise Cm3dError(f"--labels {chosen}: ${paths.LABELS_ENV}={env} is the label root of this instance's code location; "
                            f"unset it or label into {env}")
        if instance.get_materialized_partitions(FIRST_ASSET):
            raise Cm3dError(f"--labels {chosen}: the Dagster instance at {instance.root_directory} holds labels made in {current}, "
                            f"which its code location reads; label into {current}, or give {chosen} its own instance "
                            f"(set DAGSTER_HOME and {paths.HOME_ENV} to another folder)")
    if not env:
        recorded = recorded_paths()
        if recorded.get("labels") != str(chosen) or recorded.get("logs") != str(logs):
            written = record_paths(logs=str(logs), labels=str(chosen))
            print(f"the code location of {paths.data_root()} now reads labels from {chosen} and logs from {logs} "
                  f"(recorded in {written})")
    return chosen

