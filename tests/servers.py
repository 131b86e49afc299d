"""Helpers for tests that start a server process: a free loopback port, stoppable children, GraphQL."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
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
