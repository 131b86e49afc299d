"""Synthetic scenes built once per test session (a default scene takes about 3 s to write)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.generate import build_scene, write_scene
from cm3d_pipeline.synth.world import SyntheticScene

DEFAULT_SEED = 11
SMALL = SynthConfig().with_overrides(num_keyframes=2, image_width=320, image_height=180)


@pytest.fixture(scope="session")
def default_scene() -> SyntheticScene:
    """The in-memory world of the default-config scene written by `default_log`."""
    return build_scene(SynthConfig(), DEFAULT_SEED, "synth-0000")


@pytest.fixture(scope="session")
def default_log(default_scene: SyntheticScene, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A default scene (6 keyframes, 6 cameras at 800x450) written to a temporary directory."""
    return write_scene(default_scene, tmp_path_factory.mktemp("synth") / "synth-0000.mcap")
