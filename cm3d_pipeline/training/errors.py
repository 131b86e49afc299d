"""Errors of the training package: each names the file, scene, frame, box or field at fault."""

from __future__ import annotations

from pathlib import Path

from cm3d_pipeline.errors import Cm3dError


class TrainingDataError(Cm3dError):
    """Training or prediction input is missing or malformed (targets, frames, logs)."""


class CheckpointError(Cm3dError):
    """A checkpoint file is missing, unreadable, or does not fit the requested model."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        super().__init__(f"checkpoint {self.path}: {problem}")
