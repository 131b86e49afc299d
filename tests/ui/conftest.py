"""Fixtures of the browser tests: a materialized demo, the Dagster UI over it, headless chromium.

The browser is Debian's chromium driven through its chromedriver (scripts/install.sh installs
both with apt-get); Selenium never downloads a driver here. Without them the tests skip, except
under CI (CI=true), where a missing browser is an install bug and fails.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from tests.conftest import REPO_ROOT
from tests.servers import default_signals, free_port, graphql, stop_process_group

if TYPE_CHECKING:  # selenium is imported lazily: without it the tests skip instead of failing to collect
    from selenium.webdriver.remote.webdriver import WebDriver

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
SCENE = "synth-0000"  # the first scene of the demo (seed 0)
READY_TIMEOUT_S = 120
ASSETS_QUERY = "{ assetNodes { assetKey { path } } }"


@dataclass(frozen=True)
class Demo:
    """A materialized `cm3d demo` folder."""

    root: Path

    @property
    def dagster_home(self) -> Path:
        """The demo's persistent Dagster instance."""
        return self.root / "dagster"

    @property
    def labels(self) -> Path:
        """The demo's label store."""
        return self.root / "labels"


def _require_browser() -> None:
    """Skip (fail under CI) when chromium, chromedriver or selenium is missing."""
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (pip)")
    if missing:
        message = f"browser test needs {', '.join(missing)}: run bash scripts/install.sh"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)


def _asset_count(base_url: str) -> int:
    """How many asset nodes the server's GraphQL API lists (0 while it or its code location loads)."""
    answer = graphql(base_url, ASSETS_QUERY) or {}
    return len((answer.get("data") or {}).get("assetNodes") or [])


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Demo:
    """The smallest demo: 1 scene x 2 keyframes, box masks (the whole labeling DAG, ~15 s)."""
    _require_browser()
    from cm3d_pipeline.commands.cli import main

    result = Demo(tmp_path_factory.mktemp("ui") / "demo")
    result.dagster_home.mkdir(parents=True)
    # The demo only touches dagster.yaml; no telemetry from the server (no internet in CI anyway).
    (result.dagster_home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    assert main(["demo", "--out", str(result.root), "--scenes", "1", "--keyframes", "2", "--segmenter", "box"]) == 0
    return result


@pytest.fixture(scope="module")
def dagster_ui(demo: Demo) -> Iterator[str]:
    """`dagster-webserver` over the demo's instance and folders on a free loopback port; its base URL."""
    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "DAGSTER_HOME": str(demo.dagster_home), "CM3D_HOME": str(demo.root)}
    log_path = demo.root.parent / "dagster-webserver.log"
    webserver = Path(sys.executable).with_name("dagster-webserver")
    # The webserver alone (no daemon): the sensors stay idle and launch no runs under the test.
    with log_path.open("wb") as log:
        proc = subprocess.Popen([str(webserver), "-w", "workspace.yaml", "-h", "127.0.0.1", "-p", str(port)],
                                cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                                preexec_fn=default_signals, start_new_session=True)
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while proc.poll() is None and time.monotonic() < deadline and _asset_count(base_url) == 0:
            time.sleep(1)
        if _asset_count(base_url) == 0:
            tail = log_path.read_text(errors="replace")[-3000:]
            pytest.fail(f"dagster-webserver did not list assets on {base_url} within {READY_TIMEOUT_S} s; log tail:\n{tail}")
        yield base_url
    finally:
        stop_process_group(proc)


@pytest.fixture(scope="module")
def browser(dagster_ui: str) -> Iterator[WebDriver]:
    """Headless Debian chromium (Selenium), with every host but the loopback unresolvable."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    options.page_load_strategy = "eager"  # the UI is a JS app: the tests wait for what they need
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1600,1000",
                "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=options)
    try:
        driver.set_page_load_timeout(90)
        # Pre-dismiss the UI's "Join the Dagster community" dialog (browser-side flag) so screenshots show the page.
        driver.get(f"{dagster_ui}/server_info")
        driver.execute_script("window.localStorage.setItem('communityNux', JSON.stringify('1'));")
        yield driver
    finally:
        driver.quit()
