"""`cm3d register` adds a log folder's scenes and frame keys to the instance at $DAGSTER_HOME."""

from __future__ import annotations

from pathlib import Path

import dagster as dg

from cm3d_pipeline.commands.cli import main
from tests.tiny_logs import write_tiny_log


def test_register_adds_scene_and_frame_partitions(tmp_path: Path, monkeypatch, capsys) -> None:
    write_tiny_log(tmp_path / "logs" / "tiny-a.mcap", scene="tiny-a", num_keyframes=3)
    home = tmp_path / "dagster"
    home.mkdir()
    monkeypatch.setenv("DAGSTER_HOME", str(home))
    assert main(["register", "--logs", str(tmp_path / "logs")]) == 0
    instance = dg.DagsterInstance.from_config(str(home))
    assert instance.get_dynamic_partitions("scene") == ["tiny-a"]
    assert instance.get_dynamic_partitions("frame") == ["000", "001", "002"]
    assert "002|tiny-a" in capsys.readouterr().out
