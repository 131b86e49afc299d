"""A small synthetic scene (6 cameras at 800x450, 2 keyframes) written once per session, and its keyframe 1 read for lifting."""

from __future__ import annotations

from pathlib import Path

import pytest

from cm3d_pipeline.labeling.accumulate import accumulate_sweeps
from cm3d_pipeline.labeling.lanes import LaneIndex
from cm3d_pipeline.labeling.lifting import FrameGeometry
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.synth.config import SynthConfig
from cm3d_pipeline.synth.generate import generate_scene
from tests.labeling3d._helpers import exact_masks

SEED = 11


@pytest.fixture(scope="session")
def synth_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Path of a 2-keyframe synthetic log with exact instance images and GT."""
    cfg = SynthConfig().with_overrides(num_keyframes=2)
    return generate_scene(tmp_path_factory.mktemp("synth3d") / "synth-3d.mcap", cfg, SEED, "synth-3d")


@pytest.fixture(scope="module")
def frame_data(synth_log: Path):
    """Keyframe 1 of the synthetic log: frame, exact masks, 3 accumulated past sweeps, geometry, lanes."""
    with SceneLog(synth_log) as log:
        frame = log.keyframe(1)
        masks = exact_masks(log, frame)
        points = accumulate_sweeps(log.sweeps(1, 3, "past"), frame.T_ego_from_lidar)
        lanes = LaneIndex.build(log.lanes)
    return frame, masks, points, FrameGeometry.from_keyframe(frame), lanes
