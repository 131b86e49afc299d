"""The error raised when an export cannot be written from the given inputs."""

from __future__ import annotations

from pathlib import Path

from cm3d_pipeline.errors import Cm3dError


class ExportError(Cm3dError):
    """Boxes, a manifest, a log or a label store do not fit the export asked for.

    Args:
        where: The file, scene or label-store location at fault.
        problem: What is wrong, in words.
    """

    def __init__(self, where: str | Path, problem: str) -> None:
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")
