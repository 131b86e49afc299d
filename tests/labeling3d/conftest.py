"""A small synthetic scene (6 cameras at 800x450, 2 keyframes) written once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.generate import generate_scene

SEED = 11


@pytest.fixture(scope="session")
def synth_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Path of a 2-keyframe synthetic log with exact instance images and GT."""
    cfg = SynthConfig().with_overrides(num_keyframes=2)
    return generate_scene(tmp_path_factory.mktemp("synth3d") / "synth-3d.mcap", cfg, SEED, "synth-3d")
