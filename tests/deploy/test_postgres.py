"""The Dagster instance in PostgreSQL (deploy/dagster.yaml), against a real server on 127.0.0.1.

`cm3d demo` with DAGSTER_HOME at the documented yaml, and the discovery sensor's cursor across
a daemon restart. (Two scene runs at once on the multiprocess executor, with this instance and
the labels in a bucket: test_object_store.py.)
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import dagster as dg
import pytest

from tests.conftest import REPO_ROOT
from tests.deploy.conftest import instance_home, pg_instance
from tests.servers import PostgresServer, default_signals, stop_process_group

pytestmark = pytest.mark.slow

DB = "cm3d_demo"
SCENES = ["synth-0000"]


@pytest.fixture(scope="module")
def demo(postgres: PostgresServer, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """`cm3d demo` (1 scene x 2 keyframes, box masks) on a Postgres instance; its folders and env."""
    postgres.create_database(DB)
    root = tmp_path_factory.mktemp("pgdemo")
    home = instance_home(root / "dagster-home")
    out = root / "demo"
    env = {**os.environ, **postgres.env(DB), "DAGSTER_HOME": str(home)}
    done = subprocess.run([sys.executable, "-m", "cm3d_pipeline.commands.cli", "demo", "--out", str(out), "--scenes", "1",
                           "--keyframes", "2", "--segmenter", "box"], env=env, capture_output=True, text=True, timeout=600,
                          cwd=REPO_ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    return {"home": home, "out": out, "env": env, "stdout": done.stdout}


def test_cm3d_demo_with_dagster_home_keeps_its_runs_in_postgres(demo: dict, postgres: PostgresServer,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    assert f"runs in the instance at {demo['home']}" in demo["stdout"]
    # The scene's ingest, frames and rollup runs plus the summary run, all successful, as rows.
    assert postgres.query(DB, "SELECT status, count(*) FROM runs GROUP BY status") == [("SUCCESS", 4)]
    (materialized,) = postgres.query(DB, "SELECT count(*) FROM event_logs WHERE dagster_event_type = 'ASSET_MATERIALIZATION'")[0]
    assert materialized > 0
    instance = pg_instance(postgres, DB, demo["home"], monkeypatch)
    assert instance.get_materialized_partitions(dg.AssetKey("fused_pseudo_labels")) == {f"{f}|{s}" for s in SCENES for f in ("000", "001")}
    assert instance.get_materialized_partitions(dg.AssetKey("scene_export")) == set(SCENES)
    partitions = postgres.query(DB, "SELECT partitions_def_name, count(*) FROM dynamic_partitions GROUP BY 1 ORDER BY 1")
    assert partitions == [("frame", 2), ("scene", 1)]
    # Nothing went to SQLite beside the yaml.
    assert not list(demo["home"].rglob("*.db"))


def _wait_for(predicate, what: str, timeout: float = 180.0, proc: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the daemon exited ({proc.returncode}) while waiting for {what}")
        time.sleep(1.0)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def test_the_discovery_sensor_reads_its_cursor_back_after_a_daemon_restart(
    demo: dict, postgres: PostgresServer, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Runs the sensors request stay queued (max_concurrent_runs 0): this test is about the ticks.
    home = instance_home(tmp_path / "daemon-home", max_concurrent_runs=0)
    logs = tmp_path / "data" / "logs"
    logs.mkdir(parents=True)
    for scene in SCENES:
        shutil.copy(demo["out"] / "logs" / f"{scene}.mcap", logs / f"{scene}.mcap")
    env = {**demo["env"], "DAGSTER_HOME": str(home), "CM3D_HOME": str(tmp_path / "data"), "CM3D_DISCOVERY_INTERVAL_S": "1"}
    monkeypatch.setenv("DAGSTER_HOME", str(home))
    instance = pg_instance(postgres, DB, home, monkeypatch)

    def sensor_runs() -> list[str]:
        runs = instance.get_runs(dg.RunsFilter(tags={"dagster/sensor_name": "scene_log_sensor"}))
        return sorted(r.tags["dagster/run_key"] for r in runs)

    def daemon() -> subprocess.Popen:
        return subprocess.Popen(["dagster-daemon", "run", "-w", "workspace.yaml"], env=env, cwd=REPO_ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=default_signals,
                                start_new_session=True)

    first = daemon()
    try:
        keys = _wait_for(lambda: (lambda k: k if len(k) >= len(SCENES) else None)(sensor_runs()), "the first discovery tick", proc=first)
    finally:
        stop_process_group(first)
    assert [k.split("@")[0] for k in keys] == SCENES

    shutil.copy(demo["out"] / "logs" / "synth-0000.mcap", logs / "extra-0002.mcap")
    second = daemon()
    try:
        keys = _wait_for(lambda: (lambda k: k if len(k) > len(SCENES) else None)(sensor_runs()), "a tick after the restart", proc=second)
        time.sleep(3)  # a few more ticks: none may request the known scene again
        keys = sensor_runs()
    finally:
        stop_process_group(second)
    assert [k.split("@")[0] for k in keys] == ["extra-0002", *SCENES]
    assert all(r.status == dg.DagsterRunStatus.QUEUED for r in instance.get_runs(dg.RunsFilter(tags={"dagster/sensor_name": "scene_log_sensor"})))
    # The cursor stored in Postgres names both logs.
    rows = postgres.query(DB, "SELECT tick_body FROM job_ticks ORDER BY id DESC")
    cursors = [json.loads(body).get("cursor") for (body,) in rows]
    latest = next(json.loads(c) for c in cursors if c and "extra-0002" in c)
    assert sorted(latest) == ["extra-0002", *SCENES]


def test_local_runs_keep_a_pooled_connection_instead_of_one_per_query(demo: dict, postgres: PostgresServer, tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """Dagster's Postgres storages open a connection per query (NullPool); cm3d's local runs pool
    them (bookkeeping.pooled_connections), so a connection stays open between the runs' events."""
    from cm3d_pipeline.orchestration.local_runs import run_scenes
    from resources.models import Detector2D, Segmenter

    db = "cm3d_pool"
    postgres.create_database(db)
    instance = pg_instance(postgres, db, instance_home(tmp_path / "home"), monkeypatch)
    others = f"SELECT count(*) FROM pg_stat_activity WHERE datname = '{db}' AND pid <> pg_backend_pid()"
    instance.get_runs()  # a query through the unpooled storage leaves nothing open
    assert postgres.query(db, others) == [(0,)]
    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(demo["out"] / "logs" / "synth-0000.mcap", logs / "synth-0000.mcap")
    results = run_scenes(instance, logs, tmp_path / "labels", resources={"detector": Detector2D(backend="oracle"),
                                                                          "segmenter": Segmenter(backend="box")}, log_level="CRITICAL")
    assert [r.error for r in results] == [None]
    assert postgres.query(db, others)[0][0] >= 1  # held by the pool for the next run
    assert instance.get_materialized_partitions(dg.AssetKey("fused_pseudo_labels")) == {"000|synth-0000", "001|synth-0000"}
