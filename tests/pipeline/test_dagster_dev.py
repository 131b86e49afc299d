"""`dagster dev -w workspace.yaml` starts and its GraphQL API lists the cm3d assets and sensors."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT
from tests.servers import default_signals, free_port, graphql, stop_process_group

QUERY = "{ assetNodes { assetKey { path } } repositoriesOrError { ... on RepositoryConnection { nodes { sensors { name } } } } }"


def _query(port: int) -> dict | None:
    return graphql(f"http://127.0.0.1:{port}", QUERY)


@pytest.mark.slow
def test_dagster_dev_shows_assets(tmp_path: Path) -> None:
    port = free_port()
    env = {**os.environ, "DAGSTER_HOME": str(tmp_path / "dagster"), "CM3D_HOME": str(tmp_path / "cm3d")}
    (tmp_path / "dagster").mkdir()
    dagster = Path(sys.executable).with_name("dagster")
    proc = subprocess.Popen([str(dagster), "dev", "-w", "workspace.yaml", "-p", str(port), "-h", "127.0.0.1"], cwd=REPO_ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=(tmp_path / "dagster-dev.log").open("wb"),
                            preexec_fn=default_signals, start_new_session=True)
    try:
        deadline, answer = time.monotonic() + 120, None
        while time.monotonic() < deadline and proc.poll() is None:
            answer = _query(port)
            if answer and answer.get("data", {}).get("assetNodes"):
                break
            time.sleep(1)
        log = (tmp_path / "dagster-dev.log").read_text(errors="replace")[-3000:]
        assert answer and answer.get("data"), f"dagster dev did not answer on port {port}; log tail:\n{log}"
        assets = {"/".join(n["assetKey"]["path"]) for n in answer["data"]["assetNodes"]}
        assert {"scene_manifest", "ground_truth_boxes", "scene_ground_truth"} <= assets
        sensors = {s["name"] for repo in answer["data"]["repositoriesOrError"]["nodes"] for s in repo["sensors"]}
        assert "scene_log_sensor" in sensors
    finally:
        stop_process_group(proc)


def test_definitions_validate(tmp_path: Path) -> None:
    dagster = Path(sys.executable).with_name("dagster")
    env = {**os.environ, "DAGSTER_HOME": str(tmp_path), "CM3D_HOME": str(tmp_path / "cm3d")}
    done = subprocess.run([str(dagster), "definitions", "validate", "-w", "workspace.yaml"], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=120, preexec_fn=default_signals)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "passed validation" in done.stderr + done.stdout
