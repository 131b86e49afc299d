"""The one place that imports Dagster's private modules, and why (no public API exists for these).

- `StaleStatus` and `stale_status`: Dagster's own stale/fresh verdict of an asset partition (the
  UI's "stale" badge); the training tests check that our lineage gives the verdict users see.
- `dagster_tags`: the names of the tags Dagster writes on a materialization; assets.staleness
  spells them itself (run-time code imports nothing private) and a test pins them to these.
- `SqliteEventLogStorage`, `SQLITE_INDEX_SHARD`, `SQLITE_BUSY_TIMEOUT_SECONDS`: the SQLite event
  log whose per-query engines orchestration.bookkeeping replaces for cm3d's local runs; that
  module spells the class's location and the two constants, and a test pins them to these.
Run-time code (cm3d_pipeline, assets, resources) and the benchmarks never import this module.
"""

from __future__ import annotations

from typing import Any

import dagster as dg
from dagster._core.definitions import data_version as dagster_tags  # noqa: F401  (re-exported)
from dagster._core.definitions.data_version import StaleStatus
from dagster._core.storage.event_log.sqlite.sqlite_event_log import INDEX_SHARD_NAME as SQLITE_INDEX_SHARD
from dagster._core.storage.event_log.sqlite.sqlite_event_log import SqliteEventLogStorage
from dagster._core.storage.sqlite import SQLITE_BUSY_TIMEOUT_SECONDS
from dagster._utils.test.data_versions import get_stale_status_resolver


def stale_status(instance: dg.DagsterInstance, assets: list[Any], key: dg.AssetKey, partition: str | None = None) -> StaleStatus:
    """Dagster's stale status of `key` (at `partition`) among `assets` on `instance`."""
    return get_stale_status_resolver(instance, assets).get_status(key, partition)


__all__ = ["SQLITE_BUSY_TIMEOUT_SECONDS", "SQLITE_INDEX_SHARD", "SqliteEventLogStorage", "StaleStatus", "dagster_tags",
           "stale_status"]
