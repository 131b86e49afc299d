"""Shared fixtures: where the real sample data lives, and skipping when it is absent."""

from __future__ import annotations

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
