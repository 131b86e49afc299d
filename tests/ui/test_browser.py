"""End to end in a real browser: the Dagster UI over a materialized `cm3d demo` shows the asset
graph (labeling and training assets) and a per-frame partition's materialization metadata.

Fixtures (tests/ui/conftest.py): the demo, `dagster-webserver` over it, headless chromium.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar
from urllib.parse import quote

import cv2
import numpy as np
import pytest

from cm3d_pipeline.labelstore import LabelStore
from tests.ui.conftest import SCENE, Demo

if TYPE_CHECKING:
    from selenium.webdriver.remote.webdriver import WebDriver

T = TypeVar("T")
LOCATION = "cm3d_pipeline.definitions"  # the code location's name: the module workspace.yaml loads
WAIT_S = 90  # per page: a JS app on 2 slow cores
# The first scene's frames 000 and 001: 001 is not what the UI selects by default, so it shows that the
# `partition` URL parameter picks the partition. Multi-partition keys join the dimension values in the
# order of the dimension names (frame, scene): "000|synth-0000".
FRAMES = ("000", "001")
# Group graph -> assets it must draw (labeling 2D and 3D, training).
GROUP_ASSETS = {
    "labeling_2d": ("camera_detections", "camera_masks"),
    "labeling_3d": ("frame_cuboids", "fused_pseudo_labels"),
    "training": ("pretrained_detector", "detector_eval"),
}
# Text of the asset nodes of a graph (the UI draws each node as HTML inside an SVG foreignObject).
GRAPH_LABELS_JS = """
return Array.from(document.querySelectorAll('svg foreignObject > div'))
  .flatMap(e => e.innerText.split('\\n')).map(s => s.trim()).filter(s => s.length > 0);
"""
# Rows of the tables on the page as [key, value] (the metadata table is one).
TABLE_ROWS_JS = """
return Array.from(document.querySelectorAll('tr')).filter(r => r.cells.length >= 2)
  .map(r => [r.cells[0].innerText.trim(), r.cells[1].innerText.trim()]);
"""

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def _open(driver: WebDriver, base_url: str, path: str) -> None:
    """Navigate to a UI path."""
    driver.get(base_url + path)


def _wait(driver: WebDriver, what: str, probe: Callable[[WebDriver], T]) -> T:
    """Poll probe until it returns something truthy; fail naming what and showing the page text."""
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    try:
        return WebDriverWait(driver, WAIT_S, poll_frequency=0.5).until(probe)
    except TimeoutException:
        text = driver.execute_script("return document.body ? document.body.innerText : ''") or ""
        pytest.fail(f"{what} not shown within {WAIT_S} s at {driver.current_url}; page text:\n{text[:3000]}")


def _label_shows(label: str, name: str) -> bool:
    """Whether a node label is the asset name, whole or middle-truncated ("pretrain…_detector")."""
    if label == name:
        return True
    head, ellipsis, tail = label.partition("…")
    return bool(ellipsis) and len(head) + len(tail) >= 4 and name.startswith(head) and name.endswith(tail)


def _missing_from_graph(driver: WebDriver, names: tuple[str, ...]) -> list[str]:
    """The names that no node of the graph on the page shows."""
    labels: list[str] = driver.execute_script(GRAPH_LABELS_JS) or []
    return [n for n in names if not any(_label_shows(label, n) for label in labels)]


def _metadata_of(partition: str) -> Callable[[WebDriver], dict[str, str]]:
    """A probe: the page's table rows as {key: value} once it names the partition and has "boxes", else {}."""
    def probe(driver: WebDriver) -> dict[str, str]:
        page = driver.execute_script("return document.body.innerText") or ""
        rows = dict(driver.execute_script(TABLE_ROWS_JS) or [])
        return rows if partition in page and "boxes" in rows else {}
    return probe


def _assert_screenshot(driver: WebDriver, path: Path) -> None:
    """Save a PNG screenshot and check that it shows a page, not a blank or uniform image."""
    assert driver.save_screenshot(str(path)), f"could not save {path}"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 20_000, path
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] >= 500 and image.shape[1] >= 800, image is not None and image.shape
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    assert gray.std() > 5 and len(np.unique(gray)) > 32, "screenshot is nearly uniform"


def test_asset_graph_shows_labeling_and_training_assets(browser: WebDriver, dagster_ui: str, tmp_path: Path) -> None:
    for group, names in GROUP_ASSETS.items():
        _open(browser, dagster_ui, f"/locations/{LOCATION}/asset-groups/{group}")
        _wait(browser, f"asset graph of group {group} with {names}", lambda d, names=names: not _missing_from_graph(d, names))
    _assert_screenshot(browser, tmp_path / "asset_graph.png")


@pytest.mark.parametrize("frame", FRAMES)
def test_partition_page_shows_materialization_metadata(browser: WebDriver, dagster_ui: str, demo: Demo, tmp_path: Path,
                                                       frame: str) -> None:
    partition = f"{frame}|{SCENE}"
    _open(browser, dagster_ui, f"/assets/camera_detections?view=partitions&partition={quote(partition, safe='')}")
    rows = _wait(browser, f"metadata of camera_detections partition {partition}", _metadata_of(partition))
    stored = LabelStore(demo.labels).read("camera_detections", SCENE, frame)
    assert rows["boxes"] == str(stored.num_rows) and stored.num_rows > 0, rows
    # The overlay entry: an embedded image ("overlay") or a file path ("overlay_path"), by name prefix.
    assert any(key.startswith("overlay") for key in rows), sorted(rows)
    _assert_screenshot(browser, tmp_path / "partition.png")
