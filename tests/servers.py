"""Helpers for tests that start a server process: a free loopback port, stoppable children, GraphQL."""

from __future__ import annotations

import glob
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import urllib.request


def free_port() -> int:
    """A free TCP port on the loopback interface."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_signals() -> None:
    """preexec_fn: restore SIGINT/SIGTERM, which shells here may start us with ignored, so the server can be stopped."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def graphql(base_url: str, query: str) -> dict | None:
    """The answer of a Dagster webserver's GraphQL API, or None while it does not answer."""
    request = urllib.request.Request(f"{base_url}/graphql", data=json.dumps({"query": query}).encode(),
                                     headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, timeout=5) as response:
            return json.loads(response.read())
    except (OSError, ValueError):
        return None


def stop_process_group(proc: subprocess.Popen) -> None:
    """Stop the process group led by a server we started (start_new_session=True), by its own PID:
    SIGTERM, then SIGKILL after 30 s; children left by a leader that already exited are stopped too."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


# -- PostgreSQL (Debian's postgresql package) ---------------------------------------------------
def postgres_bin_dir() -> str | None:
    """The newest /usr/lib/postgresql/<version>/bin holding initdb and pg_ctl, or None."""
    candidates = [d for d in glob.glob("/usr/lib/postgresql/*/bin") if os.path.exists(os.path.join(d, "initdb"))]
    return max(candidates, key=lambda d: int(d.split("/")[-2])) if candidates else None


class PostgresServer:
    """A throwaway PostgreSQL cluster on 127.0.0.1:<free port>, trust auth, in its own temp folder.

    initdb refuses to run as root, so the cluster belongs to the `postgres` user when we are root.
    """

    def __init__(self, bin_dir: str) -> None:
        self.bin_dir = bin_dir
        self.port = free_port()
        self.root = tempfile.mkdtemp(prefix="cm3d-pg-", dir="/tmp")
        os.chmod(self.root, 0o755)
        self.data, self.sockets = os.path.join(self.root, "data"), os.path.join(self.root, "sock")
        self.as_user = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
        for folder in (self.data, self.sockets):
            os.mkdir(folder, 0o700)
            if self.as_user:
                shutil.chown(folder, "postgres", "postgres")

    def _run(self, *args: str) -> None:
        subprocess.run([*self.as_user, *args], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                       preexec_fn=default_signals, timeout=120)

    def start(self) -> "PostgresServer":
        self._run(f"{self.bin_dir}/initdb", "-D", self.data, "--auth=trust", "-U", "postgres", "-E", "UTF8")
        self._run(f"{self.bin_dir}/pg_ctl", "-D", self.data, "-l", os.path.join(self.sockets, "server.log"), "-w", "-o",
                  f"-p {self.port} -k {self.sockets} -c listen_addresses=127.0.0.1", "start")
        return self

    def create_database(self, name: str) -> None:
        import psycopg2

        conn = psycopg2.connect(host="127.0.0.1", port=self.port, user="postgres", dbname="postgres")
        try:
            conn.autocommit = True  # CREATE DATABASE cannot run in a transaction
            with conn.cursor() as cur:
                cur.execute(f'CREATE DATABASE "{name}"')
        finally:
            conn.close()

    def query(self, db: str, sql: str) -> list[tuple]:
        import psycopg2

        conn = psycopg2.connect(host="127.0.0.1", port=self.port, user="postgres", dbname=db)
        try:
            with conn.cursor() as cur:
                cur.execute(sql)
                return cur.fetchall()
        finally:
            conn.close()

    def env(self, db: str) -> dict[str, str]:
        """The CM3D_PG_* variables that deploy/dagster.yaml reads."""
        return {"CM3D_PG_HOST": "127.0.0.1", "CM3D_PG_PORT": str(self.port), "CM3D_PG_USER": "postgres",
                "CM3D_PG_PASSWORD": "", "CM3D_PG_DB": db}

    def stop(self) -> None:
        try:
            self._run(f"{self.bin_dir}/pg_ctl", "-D", self.data, "-m", "fast", "-w", "stop")
        finally:
            shutil.rmtree(self.root, ignore_errors=True)
