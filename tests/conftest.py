"""Shared fixtures: where the real sample data lives, and skipping when it is absent."""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("CM3D_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))
NUSC_SAMPLE = SHARED_DATA / "nuscenes-scene0061-kf0"
AV2_LOG = SHARED_DATA / "av2-7fab2350"
NUSC_SCENE = SHARED_DATA / "nuscenes-scene0523"


TMPFS = Path("/dev/shm")
TMPFS_MIN_FREE = 8 << 30  # a whole run writes ~1.5 GB of temporary files; leave the rest of memory alone


def _temporary_files_in_memory() -> None:
    """Temporary files (pytest's tmp_path, the Dagster instances and label stores the tests write,
    and those of the processes they start) on tmpfs when there is room and $TMPDIR is not set.

    Dagster's SQLite storage commits (and fsyncs) once per event; on this machine's disk a
    2-scene demo took 23 s with its files on disk and 21 s in memory.
    """
    if os.environ.get("TMPDIR") or not TMPFS.is_dir() or not os.access(TMPFS, os.W_OK):
        return
    stats = os.statvfs(TMPFS)
    if stats.f_bavail * stats.f_frsize < TMPFS_MIN_FREE:
        return
    folder = TMPFS / f"cm3d-tests-{os.getuid()}"
    folder.mkdir(mode=0o700, exist_ok=True)
    os.environ["TMPDIR"] = str(folder)
    tempfile.tempdir = None  # recomputed from $TMPDIR on next use


def pytest_configure(config: pytest.Config) -> None:
    """Tests never write into the user's data root and keep temporary files in memory when there is
    room; under xdist, each worker (and the processes it starts) computes on one thread.

    Two workers with torch's and OpenCV's default pools (one thread per core each) oversubscribe
    the cores: the training fixtures ran 3x slower beside another worker than alone.
    """
    if not os.environ.get("PYTEST_XDIST_WORKER"):  # the workers inherit the controller's $TMPDIR
        _temporary_files_in_memory()
    if not os.environ.get("CM3D_HOME"):  # `cm3d label` records its roots in $CM3D_HOME/resources.json
        os.environ["CM3D_HOME"] = tempfile.mkdtemp(prefix="cm3d-test-home-")
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
        os.environ.setdefault(name, "1")
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    if "cv2" in sys.modules:
        sys.modules["cv2"].setNumThreads(1)


# Seconds each test file took (setup + call + teardown of its tests) in a default run on 2 cores,
# for ordering only: `python -m pytest --store-file-durations` rewrites it. A file it does not
# list costs QUICK_TEST_COST_S per test, or SLOW_TEST_COST_S per `slow` test (pyproject.toml).
FILE_DURATIONS = Path(__file__).with_name("file_durations.json")
SLOW_TEST_COST_S, QUICK_TEST_COST_S = 15.0, 0.2


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--store-file-durations", action="store_true",
                     help=f"write each test file's seconds to {FILE_DURATIONS.name} (the order of the next runs)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Costliest test files first, each file's tests in their own order.

    `--dist loadfile` hands each worker the next whole file as it frees up; starting with the long
    files (longest processing time first) keeps both workers busy to the end instead of leaving one
    on the last long file while the other idles. xdist keeps this order only with
    `--no-loadscope-reorder` (pyproject.toml); by default it hands out files by their number of tests.
    """
    measured = json.loads(FILE_DURATIONS.read_text()) if FILE_DURATIONS.is_file() else {}
    guessed: dict[str, float] = {}
    for item in items:
        path = item.nodeid.split("::")[0]
        guessed[path] = guessed.get(path, 0.0) + (SLOW_TEST_COST_S if item.get_closest_marker("slow") else QUICK_TEST_COST_S)
    cost = {path: measured.get(path, guess) for path, guess in guessed.items()}
    rank = {path: i for i, path in enumerate(sorted(cost, key=lambda p: -cost[p]))}
    items.sort(key=lambda item: rank[item.nodeid.split("::")[0]])


_file_seconds: dict[str, float] = {}


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Sum each file's phases (under xdist the controller sees every worker's reports)."""
    path = report.nodeid.split("::")[0]
    _file_seconds[path] = _file_seconds.get(path, 0.0) + report.duration


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if session.config.getoption("store_file_durations") and not os.environ.get("PYTEST_XDIST_WORKER") and _file_seconds:
        ordered = dict(sorted(((p, round(s, 1)) for p, s in _file_seconds.items()), key=lambda kv: -kv[1]))
        from cm3d_pipeline.atomic import atomic_write_text

        atomic_write_text(FILE_DURATIONS, json.dumps(ordered, indent=0) + "\n")


def _require(path: Path) -> Path:
    """The shared real data at `path`: skips when absent, fails instead under CI=true (CI has it)."""
    if not path.exists():
        message = f"shared real data not found at {path} (set CM3D_SHARED_DATA to its folder)"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def nusc_sample_dir() -> Path:
    """The real nuScenes keyframe (scene-0061, 6 cameras, 69 GT boxes); skips when absent."""
    return _require(NUSC_SAMPLE)


@pytest.fixture(scope="session")
def nusc_scene_dir() -> Path:
    """The real nuScenes scene-0523 extract (40 keyframes, no sweep files, partial tables); skips when absent."""
    return _require(NUSC_SCENE)


@pytest.fixture(scope="session")
def av2_log_dir() -> Path:
    """The real Argoverse 2 log snippet (2 sweeps, no images); skips when absent."""
    return _require(AV2_LOG)
