"""Errors of the 2D stage: missing model weights, cameras without calibration, bad images."""

from __future__ import annotations

from pathlib import Path

from cm3d_pipeline.errors import Cm3dError, SensorLogError


class ModelWeightsError(Cm3dError):
    """A model's weights directory is missing or lacks files the backend needs."""

    def __init__(self, backend: str, path: str | Path, missing: list[str] | None = None, hint: str = "") -> None:
        self.backend = backend
        self.path = str(path)
        self.missing = list(missing or [])
        what = f"lacks {', '.join(self.missing)}" if self.missing else "does not exist"
        message = f"{backend} backend: weights directory {self.path} {what}"
        super().__init__(f"{message}; {hint}" if hint else message)


class CameraCalibrationError(Cm3dError):
    """A camera has an image at a keyframe but no calibration in the scene's log."""

    def __init__(self, scene: str, frame: int, camera: str, known: list[str]) -> None:
        self.scene, self.frame, self.camera = scene, frame, camera
        super().__init__(
            f"scene {scene}, keyframe {frame}: camera {camera} has an image but no calibration "
            f"(calibrated cameras: {', '.join(known) or 'none'})"
        )


class BackendConfigError(Cm3dError):
    """A 2D backend was configured with a value it cannot use (the field and value are named)."""

    def __init__(self, backend: str, field: str, value: object, expected: str) -> None:
        super().__init__(f"{backend} backend: {field}={value!r} is invalid; expected {expected}")


# What reading one keyframe's own data raises when that data is damaged (not the run's settings):
# the keyframe fails alone (iter_view_batches, the per-frame assets).
FRAME_DATA_ERRORS = (SensorLogError, CameraCalibrationError)
