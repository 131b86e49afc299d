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
front of Postgres for those (docs/deploy.md). Dagster's SQLite event log does the same with one
more cost: a new SQLAlchemy engine, connection and close for every query, on the index database
and on each run's own database (3,400 per 40-keyframe scene, ~30 % of a SQLite run's wall time
here); `pooled_connections` keeps one engine per database file for that instance instead
(`_SqliteEngines`), and a new run's database is a copy of an empty initialised one instead of
being created and stamped by alembic again (~60 ms per run); its connections to WAL-mode
databases commit with `synchronous=NORMAL` (no fsync per commit; SQLite's advice for WAL: durable
across a crash of the process, intact after a power loss that may roll back the last commits).

On both backends the storages ask the database's catalogue whether a table or column exists
before many ordinary queries (before every dynamic-partition lookup, every asset-record read,
every run-stats query: ~700 catalogue queries per 40-keyframe scene, ~0.9 s of it on Postgres);
`pooled_connections` remembers the answers that were yes (`_remember_schema`), since migrations
only add tables and columns.

Within one of cm3d's local runs, Dagster asks the event log whether a scene or frame partition
exists ~300 times per 40-keyframe run and lists a dimension's partitions ~250 times (to resolve
each step's partition range, its inputs' ranges and its checks' keys), one query each;
`partitions_fixed_for_run` answers the repeats from the run's first answers, as Dagster's own
sensors and asset daemon do within a tick (`CachingDynamicPartitionsLoader`). Partitions added or
deleted through this instance meanwhile clear those answers.
"""

from __future__ import annotations

import os
import tempfile
import threading
import weakref
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import dagster as dg
from sqlalchemy import create_engine, event
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.pool import NullPool

PLANNED_SUBSET_ENV = "DAGSTER_EMIT_PARTITION_SUBSET_IN_PLANNED_EVENTS"
EVENT_BATCH_ENV = "DAGSTER_EVENT_BATCH_SIZE"
SWITCHES = {PLANNED_SUBSET_ENV: "1", EVENT_BATCH_ENV: "100"}
POOL_RECYCLE_S = 3600  # reconnect after an hour (a server or proxy may drop idle connections)
POOL_OVERFLOW = 4  # connections beyond the pooled one while several are in use at once
SQLITE_RUN_ENGINES = 8  # run databases kept open besides the index (a scene's runs are consecutive)
_pooled: "weakref.WeakSet[dg.DagsterInstance]" = weakref.WeakSet()
_FIXED_MARK = "_cm3d_partitions_fixed_for_run"  # set on an event log storage inside partitions_fixed_for_run


def cheap_bookkeeping() -> dict[str, str]:
    """Set the switches this process's runs read, keeping any the environment already sets; returns them."""
    for name, value in SWITCHES.items():
        os.environ.setdefault(name, value)
    return {name: os.environ[name] for name in SWITCHES}


def pooled_connections(instance: dg.DagsterInstance) -> None:
    """Keep `instance`'s database connections open across this process's runs (once per instance;
    Postgres: a pool of one plus POOL_OVERFLOW, no statement timeout; SQLite: one engine per
    database file, `_SqliteEngines`)."""
    if instance in _pooled:
        return
    instance.optimize_for_webserver(statement_timeout=0, pool_recycle=POOL_RECYCLE_S, max_overflow=POOL_OVERFLOW)
    storage = instance.event_log_storage
    if _is_sqlite_event_log(storage):
        _SqliteEngines(storage).install()  # its has_table remembers the tables it found, per index engine
    else:
        _remember_schema(storage, ("has_table",))
    _remember_schema(storage, ("has_asset_key_col",))
    _remember_schema(instance.run_storage, ("has_run_stats_index_cols", "has_bulk_actions_selector_cols", "has_backfill_id_column",
                                            "has_bulk_action_job_name_column", "has_backfill_tags_table"))
    _pooled.add(instance)


@contextmanager
def partitions_fixed_for_run(instance: dg.DagsterInstance) -> Iterator[None]:
    """While the block runs, `instance`'s event log answers each dynamic-partition question
    (`has_dynamic_partition`, `get_dynamic_partitions`) once and repeats the answer; adding or
    deleting partitions through it clears the answers. Restored afterwards."""
    storage = instance.event_log_storage
    asked = ("has_dynamic_partition", "get_dynamic_partitions")
    changes = ("add_dynamic_partitions", "delete_dynamic_partition")
    if storage.__dict__.get(_FIXED_MARK) or not all(callable(getattr(storage, name, None)) for name in asked + changes):
        yield  # already inside such a block (its answers stand), or a storage without these methods
        return
    answers: dict[tuple, Any] = {}

    def remembering(ask: Any, name: str) -> Any:
        def answer(*args: Any, **kwargs: Any) -> Any:
            key = (name, args, tuple(sorted(kwargs.items())))
            if key not in answers:
                answers[key] = ask(*args, **kwargs)
            value = answers[key]
            return list(value) if isinstance(value, list) else value  # a caller's list is its own
        return answer

    def forgetting(change: Any) -> Any:
        def changed(*args: Any, **kwargs: Any) -> Any:
            answers.clear()
            try:
                return change(*args, **kwargs)
            finally:
                answers.clear()
        return changed

    before = {name: storage.__dict__[name] for name in (*asked, *changes) if name in storage.__dict__}
    for name in asked:
        storage.__dict__[name] = remembering(getattr(storage, name), name)
    for name in changes:
        storage.__dict__[name] = forgetting(getattr(storage, name))
    storage.__dict__[_FIXED_MARK] = True
    try:
        yield
    finally:
        for name in (*asked, *changes, _FIXED_MARK):
            storage.__dict__.pop(name, None)
        storage.__dict__.update(before)


def _remember_schema(storage: Any, names: tuple[str, ...]) -> None:
    """Make `storage`'s catalogue questions (`has_table(name)`, `has_asset_key_col(column)`, ...)
    ask the database until the answer is yes, then answer yes from memory: migrations add tables
    and columns, never drop them, so a yes stays true; a no is asked again (a migration may follow).
    Methods `storage` lacks (another storage class, another Dagster version) are left alone."""
    for name in names:
        original = getattr(storage, name, None)
        if not callable(original):
            continue
        storage.__dict__[name] = _remembering_yes(original)


def _remembering_yes(ask: Any) -> Any:
    found: set[tuple] = set()

    def remembered(*args: Any) -> bool:
        if args in found:
            return True
        answer = bool(ask(*args))
        if answer:
            found.add(args)
        return answer

    remembered.__wrapped__ = ask
    return remembered


# Dagster 1.13's SQLite event log, spelled here so that run-time code imports nothing private
# (tests/dagster_internals.py re-exports the originals and a test pins these to them).
SQLITE_EVENT_LOG_CLASS = ("dagster._core.storage.event_log.sqlite.sqlite_event_log", "SqliteEventLogStorage")
SQLITE_INDEX_SHARD = "index"
SQLITE_BUSY_TIMEOUT_S = 30


def _is_sqlite_event_log(storage: Any) -> bool:
    """Dagster's own SQLite event log (not a subclass: its _connect may differ)."""
    return (type(storage).__module__, type(storage).__name__) == SQLITE_EVENT_LOG_CLASS


def _commit_without_fsync_in_wal(dbapi_connection: Any, _record: Any) -> None:
    """A new connection to a database in WAL mode (Dagster's event logs) commits without an fsync
    each: `synchronous=NORMAL`, SQLite's advice for WAL. A commit stays durable when the process
    dies; after a power loss the database is intact and its last commits may be rolled back.
    Other journal modes keep SQLite's default (FULL), where NORMAL could corrupt on a power loss."""
    cursor = dbapi_connection.cursor()
    try:
        if str(cursor.execute("PRAGMA journal_mode").fetchone()[0]).lower() == "wal":
            cursor.execute("PRAGMA synchronous=NORMAL")
    finally:
        cursor.close()


class _SqliteEngines:
    """One SQLAlchemy engine per database file of a SqliteEventLogStorage, kept across queries.

    Replaces that storage object's `_connect(shard)` (Dagster 1.13: a new NullPool engine per
    call, initialised on first use of the shard, disposed after) with the same contract on a
    cached engine: the storage's lock held, the shard initialised once (again after `wipe` or
    `upgrade` reset that record, or when its file was deleted), one transaction per call. The
    index engine stays; the SQLITE_RUN_ENGINES most recent run databases stay open. The
    storage's `dispose` disposes them. A new run's database starts as a copy of an initialised empty
    one (`_copy_empty_run_database`) instead of being created and stamped again. Its `has_table`
    (asked before every dynamic-partition query, with an engine of its own each time) answers from
    the index engine, remembering the tables it found until the index database is initialised again.
    """

    def __init__(self, storage: Any) -> None:
        self.storage = storage
        self.engines: "OrderedDict[str, Engine]" = OrderedDict()
        self.tables: set[str] = set()
        self.lock = threading.RLock()  # initialising a database may ask has_table
        self.empty_run_database: bytes | None = None  # an initialised run database's bytes, made once

    def install(self) -> None:
        original_dispose = self.storage.dispose

        def dispose() -> None:
            self.dispose()
            original_dispose()

        self.storage._connect = self.connect
        self.storage.has_table = self.has_table
        self.storage.dispose = dispose

    def has_table(self, table_name: str) -> bool:
        with self.lock:
            if table_name in self.tables:
                return True
            engine = self.engine(SQLITE_INDEX_SHARD)
            with engine.connect() as conn:
                found = bool(engine.dialect.has_table(conn, table_name))
            if found:
                self.tables.add(table_name)
            return found

    def engine(self, shard: str) -> Engine:
        storage = self.storage
        engine = self.engines.get(shard)
        if engine is not None and (shard not in storage._initialized_dbs or not os.path.exists(storage.path_for_shard(shard))):
            self.engines.pop(shard).dispose()
            engine = None
        if engine is None and shard == SQLITE_INDEX_SHARD:
            self.tables.clear()
        if engine is None:
            fresh = shard not in storage._initialized_dbs or not os.path.exists(storage.path_for_shard(shard))
            if fresh and shard != SQLITE_INDEX_SHARD and self._copy_empty_run_database(shard):
                storage._initialized_dbs.add(shard)
                fresh = False
            engine = create_engine(storage.conn_string_for_shard(shard), pool_size=1, max_overflow=POOL_OVERFLOW,
                                   connect_args={"timeout": SQLITE_BUSY_TIMEOUT_S})
            event.listen(engine, "connect", _commit_without_fsync_in_wal)
            if fresh:
                storage._initdb(engine)
                storage._initialized_dbs.add(shard)
                engine.dispose()  # its connection predates WAL mode: the next one gets synchronous=NORMAL
            self.engines[shard] = engine
        self.engines.move_to_end(shard)
        runs = [k for k in self.engines if k != SQLITE_INDEX_SHARD]
        for old in runs[:-SQLITE_RUN_ENGINES]:
            self.engines.pop(old).dispose()
        return engine

    def _copy_empty_run_database(self, shard: str) -> bool:
        """Create a new run's database file as a copy of an empty, initialised one; False when the
        file exists already (another process made it: `_initdb` checks it as before).

        `_initdb` creates the tables and stamps the schema revision with alembic, ~60 ms per run
        here; the copy is the same bytes (the tables, the revision, WAL mode) in ~0.1 ms.
        """
        final = self.storage.path_for_shard(shard)
        if os.path.exists(final):  # a run another process made (read here): nothing to write
            return False
        if self.empty_run_database is None:
            with tempfile.TemporaryDirectory(prefix="cm3d-run-db-") as folder:
                path = os.path.join(folder, "run.db")
                engine = create_engine(f"sqlite:///{path}", poolclass=NullPool)
                self.storage._initdb(engine)
                engine.dispose()  # the last connection closed: the WAL is checkpointed into the file
                with open(path, "rb") as f:
                    self.empty_run_database = f.read()
        partial = os.path.join(os.path.dirname(final), f".{os.path.basename(final)}.{os.getpid()}.partial")
        with open(partial, "wb") as f:
            f.write(self.empty_run_database)
        try:
            os.link(partial, final)  # never replaces a database another process created meanwhile
        except OSError:  # it exists, or this file system has no hard links: `_initdb` as before
            return False
        finally:
            os.unlink(partial)
        return True

    @contextmanager
    def connect(self, shard: str) -> Iterator[Connection]:
        with self.storage._db_lock:
            with self.lock:
                engine = self.engine(shard)
            with engine.connect() as conn:
                with conn.begin():
                    yield conn

    def dispose(self) -> None:
        with self.lock:
            while self.engines:
                self.engines.popitem()[1].dispose()
