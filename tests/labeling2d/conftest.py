"""Fixtures of the 2D-stage tests: the real nuScenes keyframe imported once as a cm3d log."""

from __future__ import annotations

from pathlib import Path

import pytest

from cm3d_pipeline.importers.nusc_sample import import_nusc_sample
from cm3d_pipeline.labeling.detectors import CameraView, camera_views
from cm3d_pipeline.sensors import SceneLog


@pytest.fixture(scope="session")
def nusc_log(nusc_sample_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real nuScenes keyframe (scene-0061) as a cm3d MCAP log."""
    out = tmp_path_factory.mktemp("nusc_log")
    return import_nusc_sample(nusc_sample_dir, out, scene_name="scene-0061")[0].path


@pytest.fixture(scope="session")
def nusc_views(nusc_log: Path) -> dict[str, CameraView]:
    """Decoded camera views of the real keyframe, by camera."""
    with SceneLog(nusc_log) as log:
        return {v.camera: v for v in camera_views(log, 0)}
