"""Real servers on 127.0.0.1 for the deployment tests: PostgreSQL (Debian's package) and an
S3-compatible store (moto in server mode), each started by the test session on a free port in a
temp folder and stopped by its own PID."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import dagster as dg
import pytest

from tests.conftest import REPO_ROOT
from tests.servers import PostgresServer, default_signals, free_port, postgres_bin_dir, stop_process_group

BUCKET = "cm3d-test"


def instance_home(folder: Path, *, max_concurrent_runs: int | None = None) -> Path:
    """A DAGSTER_HOME holding deploy/dagster.yaml (optionally with another run-queue limit)."""
    folder.mkdir(parents=True, exist_ok=True)
    text = (REPO_ROOT / "deploy" / "dagster.yaml").read_text()
    if max_concurrent_runs is not None:
        assert "max_concurrent_runs: 4" in text
        text = text.replace("max_concurrent_runs: 4", f"max_concurrent_runs: {max_concurrent_runs}")
    (folder / "dagster.yaml").write_text(text)
    return folder


def pg_instance(postgres: PostgresServer, db: str, home: Path, monkeypatch: pytest.MonkeyPatch) -> dg.DagsterInstance:
    """The instance of a DAGSTER_HOME from instance_home, in this process (its yaml reads CM3D_PG_*)."""
    for key, value in postgres.env(db).items():
        monkeypatch.setenv(key, value)
    return dg.DagsterInstance.from_config(str(home))


@pytest.fixture(scope="session")
def postgres() -> Iterator[PostgresServer]:
    """A PostgreSQL cluster for the session (skipped only where no PostgreSQL server binaries are installed)."""
    pytest.importorskip("dagster_postgres", reason="the postgres extra is not installed: pip install -e '.[postgres]'")
    bin_dir = postgres_bin_dir()
    if bin_dir is None:
        pytest.skip("no PostgreSQL server binaries under /usr/lib/postgresql/*/bin (apt-get install postgresql)")
    server = PostgresServer(bin_dir).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def s3_env() -> Iterator[dict[str, str]]:
    """The AWS_* variables of a moto S3 server with the bucket BUCKET (s3fs reads them)."""
    pytest.importorskip("s3fs", reason="the s3 extra is not installed: pip install -e '.[s3]'")
    pytest.importorskip("moto.server", reason="moto[server] (dev extra) is not installed")
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=default_signals,
                            start_new_session=True)
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "cm3d-test",
           "AWS_SECRET_ACCESS_KEY": "cm3d-test", "AWS_DEFAULT_REGION": "us-east-1"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        import s3fs

        deadline = time.monotonic() + 60
        while True:
            try:
                fs = s3fs.S3FileSystem(skip_instance_cache=True)
                fs.mkdir(BUCKET)
                break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise
                time.sleep(0.3)
        yield env
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        stop_process_group(proc)
