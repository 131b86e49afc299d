"""Atomic writes: what a writer killed outright leaves behind is removed by the next write, and
nothing a live or remote writer is still writing."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from cm3d_pipeline.atomic import _HOST, atomic_write_text, remove_stale_partials


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_the_next_write_removes_a_killed_writers_temporary_and_spares_live_and_remote_ones(tmp_path: Path) -> None:
    target = tmp_path / "000.parquet"
    killed = tmp_path / f".000.parquet.{_HOST}.{_dead_pid()}.ab12cd34.partial"
    live = tmp_path / f".000.parquet.{_HOST}.{os.getpid()}.ab12cd34.partial"
    remote = tmp_path / ".000.parquet.other-pod.7.ab12cd34.partial"  # another host's writer on a shared volume
    other_file = tmp_path / f".001.parquet.{_HOST}.{_dead_pid()}.ab12cd34.partial"
    for path in (killed, live, remote, other_file):
        path.write_bytes(b"half")
    atomic_write_text(target, "whole")
    assert target.read_text() == "whole"
    assert not killed.exists() and live.exists() and remote.exists() and other_file.exists()
    assert remove_stale_partials(tmp_path / "001.parquet") == 1 and not other_file.exists()
