"""Fixtures of the export tests: a tiny log and a synthetic scene, written once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from cm3d_pipeline.synth import SynthConfig, generate_scene
from tests.tiny_logs import write_tiny_log


@pytest.fixture(scope="session")
def tiny_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three keyframes, one car per keyframe, a map (read-only: tests must not modify it)."""
    return write_tiny_log(tmp_path_factory.mktemp("logs") / "tiny-0000.mcap", num_keyframes=3)


@pytest.fixture(scope="session")
def synth_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A two-keyframe synthetic scene with six cameras and ground truth."""
    path = tmp_path_factory.mktemp("synth") / "synth-0000.mcap"
    return generate_scene(path, SynthConfig().with_overrides(num_keyframes=2), seed=0, name="synth-0000")

