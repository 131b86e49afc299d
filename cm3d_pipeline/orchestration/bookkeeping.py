"""Dagster's bookkeeping switches, set in one place: fewer and cheaper events per frame.

Both are environment variables that Dagster 1.13 reads where a run is created or executed, so
they are set (unless the environment already sets them) by `cm3d`'s local runs and by the code
location when it loads (its run workers and step processes inherit them). The daemon and the
webserver create runs too: deploy/helm-values.yaml sets them there, and docs/pipeline.md says how
for `dagster dev`.

- DAGSTER_EMIT_PARTITION_SUBSET_IN_PLANNED_EVENTS=1: one ASSET_MATERIALIZATION_PLANNED event per
  asset per run, carrying the run's partition subset, instead of one per partition (dagster PRs
  #28113, #29288). Measured on 2 scenes x 10 keyframes here: 34.8 -> 27.6 events per frame. The
  trade-off: a run that fails no longer marks each of its frames failed in the asset's partition
  status (they show as missing; a damaged keyframe is still recorded as failed alone by cm3d).
- DAGSTER_EVENT_BATCH_SIZE=100: a step's materializations are written through
  `store_event_batch`, which the Postgres event log turns into one multi-row INSERT (dagster PR
  #19862); the SQLite event log writes them one by one either way.

And one switch on the instance object (`pooled_connections`): Dagster's Postgres storages open a
new connection for every query (SQLAlchemy NullPool, so that many processes hold none open);
cm3d's local runs write thousands of events from one process, so they keep a small pool open
instead, as Dagster's webserver does (`DagsterInstance.optimize_for_webserver`). Run workers and
step processes the daemon starts build their own instance and keep NullPool: put PgBouncer in
front of Postgres for those (docs/deploy.md).
"""

from __future__ import annotations

import os
import weakref

import dagster as dg

PLANNED_SUBSET_ENV = "DAGSTER_EMIT_PARTITION_SUBSET_IN_PLANNED_EVENTS"
EVENT_BATCH_ENV = "DAGSTER_EVENT_BATCH_SIZE"
SWITCHES = {PLANNED_SUBSET_ENV: "1", EVENT_BATCH_ENV: "100"}
POOL_RECYCLE_S = 3600  # reconnect after an hour (a server or proxy may drop idle connections)
POOL_OVERFLOW = 4  # connections beyond the pooled one while several are in use at once
_pooled: "weakref.WeakSet[dg.DagsterInstance]" = weakref.WeakSet()


def cheap_bookkeeping() -> dict[str, str]:
    """Set the switches this process's runs read, keeping any the environment already sets; returns them."""
    for name, value in SWITCHES.items():
        os.environ.setdefault(name, value)
    return {name: os.environ[name] for name in SWITCHES}


def pooled_connections(instance: dg.DagsterInstance) -> None:
    """Keep `instance`'s database connections open across this process's runs (once per instance;
    Postgres: a pool of one plus POOL_OVERFLOW, no statement timeout; SQLite: nothing changes)."""
    if instance in _pooled:
        return
    instance.optimize_for_webserver(statement_timeout=0, pool_recycle=POOL_RECYCLE_S, max_overflow=POOL_OVERFLOW)
    _pooled.add(instance)
