"""Commands exit cleanly: no abort at interpreter shutdown after the work is done.

Arrow reads ahead on its own I/O threads and frees those buffers later on them; a buffer over
Python memory freed while the interpreter finalizes aborts the process (SIGABRT, exit -6, after
everything was written and printed). Reading label-store Parquet through a Python file object did
that in 80 of 100 short processes here; the label store now reads into Arrow-owned memory.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from cm3d_pipeline.labelstore import LabelStore
from cm3d_pipeline.synth import SynthConfig, generate_scene
from tests.conftest import REPO_ROOT

RUNS = 10  # short reader processes (~1 s each): the abort showed in 80 of 100, so 10 miss it with p = 1e-7
LABEL_RUNS = 2  # whole `cm3d label` runs (~12 s each) in the default run; `pytest -m soak` runs LABEL_SOAK_RUNS
LABEL_SOAK_RUNS = 30

# A short process that reads a store's tables, local and remote (fsspec memory://), then exits at once.
_READER = """
import sys
from cm3d_pipeline.labelstore import LabelStore
local, remote = LabelStore(sys.argv[1]), LabelStore("memory://cm3d-exit/labels")
for frame in local.frames("boxes", "scene-a"):
    remote.write("boxes", local.read("boxes", "scene-a", frame), scene="scene-a", frame=frame)
tables = [store.read("boxes", "scene-a", f) for _ in range(4) for store in (local, remote) for f in local.frames("boxes", "scene-a")]
assert sum(t.num_rows for t in tables) > 0
sys.exit(0)
"""


def _env(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "CM3D_VERBOSE"}
    env.update(DAGSTER_HOME=str(tmp_path / "dagster"), CM3D_HOME=str(tmp_path), PYTHONPATH=str(REPO_ROOT))
    return env


def _statuses(cmd: list[str], tmp_path: Path, runs: int) -> list[tuple[int, str]]:
    """(exit status, last stderr line) of `runs` runs of `cmd` in a row."""
    out = []
    for _ in range(runs):
        done = subprocess.run(cmd, cwd=REPO_ROOT, env=_env(tmp_path), capture_output=True, text=True, timeout=300)
        out.append((done.returncode, (done.stderr.strip().splitlines() or [""])[-1]))
    return out


@pytest.mark.slow
def test_reading_labels_then_exiting_never_aborts(tmp_path: Path) -> None:
    store = LabelStore(tmp_path / "labels")
    rng = np.random.default_rng(0)
    for i in range(12):  # several row groups' worth of columns per file, as the stages write them
        store.write("boxes", pa.table({"x": rng.normal(size=5000), "cls": ["car"] * 5000}), scene="scene-a", frame=f"{i:03d}")
    statuses = _statuses([sys.executable, "-c", _READER, str(tmp_path / "labels")], tmp_path, RUNS)
    assert [s for s, _ in statuses] == [0] * RUNS, statuses


def _label_runs(tmp_path: Path, runs: int) -> None:
    logs = tmp_path / "logs"
    generate_scene(logs / "synth-0000.mcap", SynthConfig().with_overrides(num_keyframes=1, image_width=64, image_height=36),
                   seed=0, name="synth-0000")
    cmd = [sys.executable, "-m", "cm3d_pipeline.commands.cli", "label", "--logs", str(logs), "--labels", str(tmp_path / "labels"),
           "--detector", "oracle", "--segmenter", "box"]
    statuses = _statuses(cmd, tmp_path, runs)
    assert [s for s, _ in statuses] == [0] * runs, statuses


@pytest.mark.slow
def test_cm3d_label_exits_cleanly_run_after_run(tmp_path: Path) -> None:
    """A few whole runs in the default suite (the reader test above catches the cause itself)."""
    _label_runs(tmp_path, LABEL_RUNS)


@pytest.mark.soak
def test_cm3d_label_exits_cleanly_run_after_run_soak(tmp_path: Path) -> None:
    """Enough whole runs to catch a one-in-ten abort with probability > 0.95 (on demand: pytest -m soak)."""
    _label_runs(tmp_path, LABEL_SOAK_RUNS)
