"""A keyframe a stage could not process, stored in its place so that the scene's other keyframes land.

A damaged keyframe (an undecodable image, a NaN sweep, a missing message) fails alone: the
stage stores a `FrameFailure` for it instead of a value, every later stage passes that record
on unchanged, and the scene-level rollups leave the frame out and say so. The record names the
stage where the frame failed and the file, topic and time at fault.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from cm3d_pipeline.errors import Cm3dError, SensorLogError

MARKER = "cm3d_frame_failure"  # the one key of a stored failure record (JSON)


@dataclass(frozen=True)
class FrameFailure:
    """Why a keyframe has no value: where it failed first and the one-line error.

    Attributes:
        stage: the asset that could not process the frame.
        error: the error's message (names file, topic and time when the log is at fault).
        file, topic, timestamp_ns: the log, topic and message time at fault ("" / None if unknown).
    """

    stage: str
    error: str
    file: str = ""
    topic: str = ""
    timestamp_ns: int | None = None

    @classmethod
    def of(cls, stage: str, exc: Cm3dError) -> "FrameFailure":
        """The record of a frame that raised `exc` in `stage`."""
        if isinstance(exc, SensorLogError):
            return cls(stage, str(exc), exc.path, exc.topic or "", exc.timestamp_ns)
        return cls(stage, str(exc))

    @property
    def line(self) -> str:
        """One line for logs and command output."""
        return f"{self.stage}: {self.error}"

    def to_stored(self) -> dict[str, Any]:
        """The JSON object the label store keeps in the frame's place."""
        return {MARKER: asdict(self)}

    @classmethod
    def from_stored(cls, value: Any) -> "FrameFailure | None":
        """The failure a stored value records, or None when it is an ordinary value."""
        if isinstance(value, dict) and set(value) == {MARKER}:
            return cls(**value[MARKER])
        return None


def split_failures(values: dict[str, Any]) -> tuple[dict[str, Any], dict[str, FrameFailure]]:
    """(ordinary values, failure records) of a dict keyed by partition or frame key."""
    ok = {k: v for k, v in values.items() if not isinstance(v, FrameFailure)}
    return ok, {k: v for k, v in values.items() if isinstance(v, FrameFailure)}
