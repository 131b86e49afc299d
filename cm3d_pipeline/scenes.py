"""Scene discovery in a log directory, frame keys, and the scene manifest.

A scene's name is its log file's stem (`<log_dir>/<scene>.mcap`); frames are keyframe
indices written zero-padded (`"007"`), so Dagster's multi-partition key is `"007|scene"`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from cm3d_pipeline.errors import Cm3dError, PartitionError
from cm3d_pipeline.paths import SCENE_NAME_RULE, valid_scene_name
from cm3d_pipeline.sensors.reader import SceneLog
from cm3d_pipeline.sensors import topics
from cm3d_pipeline.storage import StoragePath, as_path, exists_dir, list_dir

logger = logging.getLogger(__name__)

FRAME_KEY_WIDTH = 3
MAX_FRAMES = 10**FRAME_KEY_WIDTH


def frame_key(index: int) -> str:
    """Zero-padded frame key of a keyframe index, e.g. 7 -> "007"."""
    if not 0 <= index < MAX_FRAMES:
        raise Cm3dError(f"keyframe index {index} outside 0..{MAX_FRAMES - 1}; subsample keyframes when importing")
    return f"{index:0{FRAME_KEY_WIDTH}d}"


def frame_index(key: str) -> int:
    """Inverse of frame_key."""
    if not (len(key) == FRAME_KEY_WIDTH and key.isdigit()):
        raise PartitionError(key, f"a frame key is {FRAME_KEY_WIDTH} digits, e.g. '000'")
    return int(key)


@dataclass(frozen=True)
class LogFile:
    """A sensor log found in a log folder or bucket prefix, with what identifies a version of it."""

    scene: str
    path: StoragePath
    size: int
    version: str  # size and mtime (local files) or size and ETag (objects): changes when the file does


def discover_logs(directory: str | Path, skipped: list[LogFile] | None = None) -> dict[str, LogFile]:
    """All `<scene>.mcap` logs in `directory`, a folder or an fsspec URL prefix (not recursive;
    hidden and partial files ignored), listed in one call.

    A file whose name is not a valid scene name is left out, never the others: it is appended
    to `skipped` when given (the discovery sensor reports it once), else logged as a warning.

    Raises:
        Cm3dError: the directory does not exist.
    """
    directory = as_path(directory)
    if not exists_dir(directory):
        raise Cm3dError(f"sensor-log directory {directory} does not exist")
    found: dict[str, LogFile] = {}
    for entry in list_dir(directory):
        path = entry.path
        if entry.is_dir or path.suffix != ".mcap" or path.name.startswith("."):
            continue
        log = LogFile(path.stem, path, entry.size, entry.version)
        if not valid_scene_name(path.stem):
            if skipped is None:
                logger.warning("%s: skipped: %s", path, SCENE_NAME_RULE)
            else:
                skipped.append(log)
            continue
        found[path.stem] = log
    return found


def select_scenes(directory: str | Path, names: str | None) -> tuple[dict[str, LogFile], list[str]]:
    """The logs of `directory` and the chosen scenes: the comma-separated `names`, or every log.

    Raises:
        Cm3dError: a named scene has no log there (naming the ones it has).
    """
    found = discover_logs(directory)
    scenes = [s for s in names.split(",") if s] if names else sorted(found)
    unknown = [s for s in scenes if s not in found]
    if unknown:
        raise Cm3dError(f"scenes {unknown} have no log in {directory}; it has {sorted(found)}")
    return found, scenes


def build_manifest(log: SceneLog) -> dict:
    """What a scene holds: frames, cameras, time span and which optional parts are present."""
    info = log.info
    start, end = info.time_span_ns
    images_per_camera = {
        cam: sum(kf.camera_timestamps_ns.get(cam) is not None for kf in info.keyframes) for cam in info.cameras
    }
    return {
        "scene": log.path.stem,
        "name": info.name,
        "dataset": info.dataset,
        "path": str(log.path),
        "num_keyframes": len(info.keyframes),
        "num_sweeps": len(info.sweep_timestamps_ns),
        "frames": [frame_key(kf.index) for kf in info.keyframes],
        "keyframe_tokens": [kf.token for kf in info.keyframes],
        "keyframe_timestamps_ns": [kf.lidar_timestamp_ns for kf in info.keyframes],
        "keyframe_ego_translation": [list(kf.ego_pose[:3]) if kf.ego_pose else None for kf in info.keyframes],
        "cameras": list(info.cameras),
        "images_per_camera": images_per_camera,
        # 0 marks a LiDAR-only keyframe: its labels are the class-agnostic LiDAR-only boxes.
        "images_per_keyframe": [sum(t is not None for t in kf.camera_timestamps_ns.values()) for kf in info.keyframes],
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) / 1e9,
        "has_annotations": info.has_annotations,
        "has_map": info.has_map,
        "num_lanes": len(log.lanes),
        "has_instances": info.has_instances,
        "topics": sorted(log.topics),
        "format_version": topics.FORMAT_VERSION,
    }


def changed_logs(found: dict[str, LogFile], seen_versions: dict[str, str]) -> list[LogFile]:
    """Logs that are new or whose size/mtime changed since `seen_versions` (scene -> version)."""
    return [log for scene, log in sorted(found.items()) if seen_versions.get(scene) != log.version]
