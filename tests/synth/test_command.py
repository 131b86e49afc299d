"""`cm3d synth` end to end on a tiny configuration."""

from __future__ import annotations

from pathlib import Path

from cm3d_pipeline.commands.cli import main
from cm3d_pipeline.sensors import SceneLog


def test_cli_writes_the_requested_scenes(tmp_path: Path, capsys) -> None:
    argv = ["synth", "--out", str(tmp_path), "--scenes", "2", "--seed", "5", "--keyframes", "2",
            "--image-width", "160", "--image-height", "90"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "synth-0000.mcap" in out and "synth-0001.mcap" in out
    with SceneLog(tmp_path / "synth-0001.mcap") as log:
        assert log.num_keyframes == 2 and log.cameras["CAM_FRONT"].width == 160
    assert main(argv) == 2  # exists, no --overwrite: a clear error, exit code 2
    assert "already exists" in capsys.readouterr().err
    assert main(argv + ["--overwrite"]) == 0
