"""Bad input to the 2D stage fails with errors naming what is missing."""

from __future__ import annotations

from pathlib import Path

import pytest

from cm3d_pipeline.errors import SensorLogError
from cm3d_pipeline.labeling.detectors import CameraCalibrationError
from cm3d_pipeline.labeling.detectors.frames import camera_views, keyframe_views
from cm3d_pipeline.sensors import SceneLog
from tests.tiny_logs import copy_log_without, write_tiny_log


def test_undecodable_image_names_file_topic_and_time(tmp_path: Path) -> None:
    path = write_tiny_log(tmp_path / "bad.mcap", image_bytes=b"\xff\xd8 not a jpeg")
    with SceneLog(path) as log, pytest.raises(SensorLogError, match=r"bad.mcap, topic /CAM_FRONT/image, timestamp \d+ ns: image .* cannot be decoded"):
        camera_views(log, 0)


def test_camera_without_calibration(tmp_path: Path) -> None:
    path = write_tiny_log(tmp_path / "ok.mcap", cameras=("CAM_FRONT", "CAM_BACK"))
    with SceneLog(path) as log:
        frame = log.keyframe(0)
        del frame.cameras["CAM_BACK"]
        with pytest.raises(CameraCalibrationError, match="keyframe 0: camera CAM_BACK has an image but no calibration .*CAM_FRONT"):
            keyframe_views(log, frame)
    # A log whose calibration topic is missing altogether is refused when opened.
    stripped = copy_log_without(path, tmp_path / "nocal.mcap", topic="/CAM_BACK/camera_info")
    with pytest.raises(SensorLogError, match="/CAM_BACK/camera_info"):
        SceneLog(stripped)
